"""The paper's iterative solver of the linear Bellman equation, in log space.

``log_z ← -q/λ + log G[Z]`` on the interior, ``-h/λ`` on the boundary, from ``-inf`` (so the
iterates rise monotonically to the solution and a state turns finite exactly when a finite exit
becomes reachable in that many steps). Convergence is judged per state in log space.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .operator import log_passive_apply
from .problem import FirstExitProblem, format_state

# Successive-change ratios kept to estimate the contraction rate ρ (their max: conservative).
RATE_WINDOW = 3
# Iterations without a decrease of the change after which the iteration has stagnated at round-off.
STAGNATION = 20


def bellman_update(problem: FirstExitProblem, log_z: Tensor) -> Tensor:
    """One application of the log-space Bellman operator ``T``: ``(F, *S) -> (F, *S)``."""
    interior_value = log_passive_apply(log_z, problem.passive).add_(problem.neg_q_over_lam)
    return torch.where(problem.boundary, problem.log_z_boundary, interior_value)


def relative_change(new: Tensor, old: Tensor) -> Tensor:
    """Per task ``max |new - old| / (1 + |new|)``: ``inf`` where a state just turned finite."""
    # In place, few passes (this runs every sweep on the whole log_z): -inf - -inf = NaN -> 0.
    diff = (new - old).abs_().div_(new.abs().add_(1))
    return torch.nan_to_num_(diff, nan=0.0, posinf=math.inf).flatten(1).amax(1)


def raise_if_unreachable(problem: FirstExitProblem, log_z: Tensor) -> None:
    """Raise on an interior state with ``log_z = -inf`` once the reachable set has settled."""
    stuck = (problem.interior & torch.isneginf(log_z)).flatten(1)
    if bool(stuck.any()):
        task, flat = stuck.nonzero()[0].tolist()
        count = int(stuck.sum())
        raise ValueError(
            f"interior state {format_state(flat, problem.state_shape)} (and {count - 1} more) of task {task} "
            "cannot reach any finite-cost exit (log_z = -inf); fix the model or pass allow_unreachable=True"
        )


class FixedPointRun:
    """Iterates ``T`` and keeps the bookkeeping (history, rate estimate, error estimate)."""

    def __init__(self, problem: FirstExitProblem, allow_unreachable: bool):
        self.problem = problem
        self.allow_unreachable = allow_unreachable
        self.log_z = problem.log_z_boundary.clone()
        self.history: list[float] = []
        self.ratios: list[float] = []
        self.settled = False  # the set of finite states has stopped growing
        self.best, self.since_best = math.inf, 0

    @property
    def rate(self) -> float:
        """Estimated contraction rate ρ̂ of the change (max of the last few ratios)."""
        return max(self.ratios[-RATE_WINDOW:]) if len(self.ratios) >= 2 else math.nan

    @property
    def error_estimate(self) -> float:
        """``Δ ρ̂/(1 - ρ̂)``: the distance to the fixed point if the change keeps contracting at ρ̂."""
        if not self.settled or not self.history:
            return math.inf
        delta, rho = self.history[-1], self.rate
        if delta == 0:
            return 0.0
        if math.isnan(rho) or rho >= 1:
            return math.inf
        return delta * rho / (1 - rho)

    @property
    def stagnated(self) -> bool:
        return self.since_best >= STAGNATION

    def step(self) -> float:
        new = bellman_update(self.problem, self.log_z)
        delta = float(relative_change(new, self.log_z).max())
        self.log_z = new
        if not self.settled and math.isfinite(delta):
            self.settled = True
            if not self.allow_unreachable:
                raise_if_unreachable(self.problem, new)
        if self.settled and self.history and math.isfinite(self.history[-1]) and self.history[-1] > 0:
            self.ratios.append(delta / self.history[-1])
        self.history.append(delta)
        if delta < self.best:
            self.best, self.since_best = delta, 0
        else:
            self.since_best += 1
        return delta
