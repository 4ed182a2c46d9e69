"""The paper's iterative solver of the linear Bellman equation, in log space.

``log_z ← -q/λ + log G[Z]`` on the interior, ``-h/λ`` on the boundary, by default from ``-inf``
(so the iterates rise monotonically to the solution and a state turns finite exactly when a
finite exit becomes reachable in that many steps), or from a given start (see :func:`~torch_lsoc.discrete.solve`).
Convergence is judged per state in log space.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._linear_sweeps import LinearSweeps
from ._operator import JOINT_STENCIL_BLOCK, Buffers, log_passive_apply
from ._problem import FirstExitProblem, format_state
from ._support import successor_in

# Successive-change ratios kept to estimate the contraction rate ρ (their max: conservative).
RATE_WINDOW = 3
# Iterations without a decrease of the change after which the iteration has stagnated at round-off.
STAGNATION = 20
# Changes above this many roundings of the dtype measure contraction, not round-off.
ROUND_OFF_CHANGES = 16
# Elements of one block of the change's passes on CPU: cache-sized, as the joint stencil products'.
CHANGE_BLOCK = JOINT_STENCIL_BLOCK


def bellman_update(problem: FirstExitProblem, log_z: Tensor, buffers: Buffers | None = None) -> Tensor:
    """One application of the log-space Bellman operator ``T``: ``(F, *S) -> (F, *S)``, a new tensor."""
    new = log_passive_apply(log_z, problem.passive, buffers).add_(problem.neg_q_over_lam)
    flat = new.view(new.shape[0], -1)
    flat.index_copy_(1, problem.boundary_index, problem.boundary_log_z)
    return new


def relative_change(new: Tensor, old: Tensor, *, may_fall: bool = True, any_neg_inf: bool = True) -> Tensor:
    """Per task ``max |new - old| / (1 + |new|)``: ``inf`` where a state turned finite or ``-inf``,
    ``0`` where it stayed ``-inf``.

    ``may_fall=False`` and ``any_neg_inf=False`` promise that no finite state of ``old`` is ``-inf``
    in ``new`` and that no state of either is ``-inf``: each skips passes over the whole tensor.
    """
    # This runs every sweep on the whole log_z: on CPU in column blocks of CHANGE_BLOCK elements,
    # so that its 5 passes over a block stay in cache; elsewhere in one block.
    new_flat, old_flat = new.reshape(new.shape[0], -1), old.reshape(old.shape[0], -1)
    n = new_flat.shape[1]
    width = max(1, CHANGE_BLOCK // new_flat.shape[0]) if new.device.type == "cpu" else n
    if width >= n:  # one block (small problems, where each op's overhead is what costs): no scratch views
        out = _block_change(new_flat, old_flat, None, None, any_neg_inf)
    else:
        scratch = new_flat.new_empty(2, new_flat.shape[0], width)
        out = None
        for j in range(0, n, width):
            a, b = new_flat[:, j : j + width], old_flat[:, j : j + width]
            block = _block_change(a, b, scratch[0, :, : a.shape[1]], scratch[1, :, : a.shape[1]], any_neg_inf)
            out = block if out is None else torch.maximum(out, block, out=out)
    if not may_fall:
        return out
    # -inf after a finite value (possible only from a warm start) reads NaN above: a change.
    fell = torch.isneginf(new) & (old > -math.inf)  # old is finite or -inf: one comparison
    return torch.where(fell.flatten(1).any(1), math.inf, out)


def _block_change(a: Tensor, b: Tensor, diff: Tensor | None, denominator: Tensor | None, any_neg_inf: bool) -> Tensor:
    """``max |a - b| / (1 + |a|)`` per row of ``(F, n)`` blocks, into the scratch ``diff`` and
    ``denominator`` (``None``: new tensors)."""
    diff = torch.sub(a, b, out=diff).abs_()
    diff.div_(torch.abs(a, out=denominator).add_(1))
    if any_neg_inf:  # -inf - -inf is NaN: no change; -inf next to a finite value: an infinite one
        torch.nan_to_num_(diff, nan=0.0, posinf=math.inf)
    return diff.amax(1)


def may_fall(problem: FirstExitProblem, start: Tensor) -> bool:
    """Whether a finite state of an iterate from ``start`` may turn ``-inf``: only where some finite
    interior state has no finite successor. Otherwise no finite state ever has only ``-inf``
    successors (by induction over the sweeps), e.g. from ``-inf``, where the iterates only rise,
    or from a start finite on every state that can exit."""
    finite = start > -math.inf
    return bool((problem.interior & finite & ~successor_in(finite, problem.passive)).any())


def raise_if_unreachable(problem: FirstExitProblem, log_z: Tensor) -> None:
    """Raise on an interior state with ``log_z = -inf`` once the reachable set has settled."""
    raise_if_stuck(problem, problem.interior & torch.isneginf(log_z))


def raise_if_stuck(problem: FirstExitProblem, stuck: Tensor) -> None:
    """Raise on the first state of the ``(F, S..)`` mask ``stuck``: interior states that cannot exit."""
    stuck = stuck.flatten(1)
    if bool(stuck.any()):
        task, flat = stuck.nonzero()[0].tolist()
        count = int(stuck.sum())
        raise ValueError(
            f"interior state {format_state(flat, problem.state_shape)}{f' (and {count - 1} more)' if count > 1 else ''} of task {task} "
            "cannot reach any finite-cost exit (log_z = -inf); fix the model or pass allow_unreachable=True"
        )


class FixedPointRun:
    """Iterates ``T`` and keeps the bookkeeping (history, rate estimate, error estimate)."""

    def __init__(self, problem: FirstExitProblem, allow_unreachable: bool, init: Tensor | None = None,
                 init_may_fall: bool | None = None):
        self.problem = problem
        self.allow_unreachable = allow_unreachable
        # A given start has had its unreachable states checked and set to -inf already.
        self.checked = init is not None
        self.log_z = problem.log_z_boundary.clone() if init is None else init
        # Settled once, so that every sweep's change takes no pass it does not need
        # (``init_may_fall``: known already, e.g. from the warm start).
        self.may_fall = init is not None and (may_fall(problem, init) if init_may_fall is None else init_may_fall)
        self.any_neg_inf = init is None or self.may_fall or bool(torch.isneginf(init).any())
        self.buffers = Buffers()
        # Sweeps in linear space where they are exact (see _linear_sweeps), until they cannot be trusted.
        self.linear = LinearSweeps.start(problem, self.log_z, self.buffers, self.any_neg_inf)
        self.history: list[float] = []
        self.ratios: list[float] = []
        # Per task, where F > 1: the tasks contract at their own rates, and the ratio of the largest
        # changes is the fast task's while the slow one's smaller change is what remains (F = 3:
        # "converged" at tol 5e-6 on the rate 0.32 of the task with the largest change, 6.3e-6
        # off in a task contracting at 0.59).
        self.task_changes: list[float] = []  # the last sweep's
        self.task_ratios: list[list[float]] = []  # per task, as ``ratios``
        self.settled = False  # the set of finite states has stopped growing
        self.best, self.since_best = math.inf, 0

    @property
    def rate(self) -> float:
        """Estimated contraction rate ρ̂ of the change (max of the last few ratios)."""
        return max(self.ratios[-RATE_WINDOW:]) if len(self.ratios) >= 2 else math.nan

    @property
    def error_estimate(self) -> float:
        """``Δ ρ̂/(1 - ρ̂)``: the distance to the fixed point if the change keeps contracting at ρ̂
        (with ``F > 1`` tasks, each task's own, and the largest of them).

        Where the change is exactly 0 the iterate is a fixed point of the rounded sweep, which can
        lie a rounding ``ε`` of the dtype per sweep, accumulated at the contraction measured above
        round-off, from the true one: ``ε ρ̃/(1 - ρ̃)`` (float32 with ρ̃ ≈ 1 - 1e-4: 1.3e-4 off with
        the change 0). With no such contraction measured (e.g. from the solution itself) it is 0.
        """
        if not self.settled or not self.history:
            return math.inf
        if self.task_changes:
            # A task whose change is at round-off flickers (ratios at or above 1 there) while the
            # others still contract: it reads as settled at the dtype's rounding.
            noise = ROUND_OFF_CHANGES * torch.finfo(self.log_z.dtype).eps
            return max(self._estimate(0.0 if delta <= noise else delta, ratios[-RATE_WINDOW:])
                       for delta, ratios in zip(self.task_changes, self.task_ratios, strict=True))
        return self._estimate(self.history[-1], self.ratios[-RATE_WINDOW:])

    def _estimate(self, delta: float, ratios: list[float]) -> float:
        """``Δ ρ̂/(1 - ρ̂)`` of one series of changes, ``ρ̂`` the max of its last few ratios."""
        if delta == 0:
            return self._rounding_error()
        rho = max(ratios) if len(ratios) >= 2 else math.nan
        if math.isnan(rho) or rho >= 1:
            return math.inf
        return delta * rho / (1 - rho)

    def _rounding_error(self) -> float:
        eps = torch.finfo(self.log_z.dtype).eps
        above = ROUND_OFF_CHANGES * eps
        ratios = [b / a for a, b in zip(self.history, self.history[1:], strict=False) if above < a <= 1 and b > above]
        if len(ratios) < 2:
            return 0.0
        rho = max(ratios[-RATE_WINDOW:])
        return math.inf if rho >= 1 else eps * rho / (1 - rho)

    @property
    def stagnated(self) -> bool:
        return self.since_best >= STAGNATION

    @property
    def change_options(self) -> tuple[bool, bool]:
        """:func:`relative_change`'s ``may_fall`` and ``any_neg_inf`` for this run's iterates (and so for ``T`` of its last one)."""
        return self.may_fall, self.any_neg_inf

    def change(self, new: Tensor, old: Tensor) -> Tensor:
        """:func:`relative_change` with what this run knows of its iterates."""
        return relative_change(new, old, may_fall=self.may_fall, any_neg_inf=self.any_neg_inf)

    def step(self) -> float:
        new = None if self.linear is None else self.linear.step()
        if new is None:
            self.linear = None
            new = bellman_update(self.problem, self.log_z, self.buffers)
        per_task = self.change(new, self.log_z)
        changes = per_task.tolist() if per_task.numel() > 1 else None
        delta = max(changes) if changes is not None else float(per_task.max())
        self.buffers.give(self.log_z)
        self.log_z = new
        if not self.settled and math.isfinite(delta):
            self.settled = True
            if not (self.allow_unreachable or self.checked):
                raise_if_unreachable(self.problem, new)
        # A ratio measures contraction only once the change is below 1 (every state within 1 + |log_z|
        # of its last value): the first ratio after a start far below, e.g. 0.93 / 3415, made a rate
        # of 3e-4 that stopped a float32 run 6e-4 off after 3 sweeps.
        if self.settled and self.history and 0 < self.history[-1] <= 1:
            self.ratios.append(delta / self.history[-1])
        if changes is not None:
            if not self.task_changes:
                self.task_ratios = [[] for _ in changes]
            elif self.settled:
                for ratios, a, b in zip(self.task_ratios, self.task_changes, changes, strict=True):
                    if 0 < a <= 1:
                        ratios.append(b / a)
            self.task_changes = changes
        self.history.append(delta)
        if delta < self.best:
            self.best, self.since_best = delta, 0
        elif math.isfinite(delta):  # not while states still turn finite: that takes as many sweeps as the longest path to an exit
            self.since_best += 1
        return delta
