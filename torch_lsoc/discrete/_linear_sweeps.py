"""Fixed-point sweeps that carry the iterate in linear space too: one ``log`` per state and sweep, no ``exp``.

A log-space sweep (the joint fast path of :mod:`._operator`) shifts ``log_z`` by each task's max
``s``, exponentiates (floored at ``e^-650``), applies the passive operator in linear space, and
checks the sums ``S`` against the trusted ``e^-550`` before ``log_z ← log S + s - q/λ``. Its
``exp`` recomputes what the sweep before already had in linear space: ``e^{-q/λ} S``. So where
no state of the iterate is ``-inf`` (a start finite wherever a state can exit, such as
``init="above"`` where every state can and no exit is forbidden), a float64 run keeps that
product, floored as the exp is, as the next sweep's linear input, and a sweep is

    S = P̄ z;   log_z = log S + s - q/λ (interior), -h/λ (boundary);   z = max(e^{-q/λ} S, floor), e^{-h/λ - s} (boundary)

with ``s`` fixed at the start's max. The iterate's max never rises (``T`` never exceeds the max of
its argument: ``P̄`` is stochastic to its row-sum tolerance, ``q >= 0``, the boundary is fixed), so
``S <= 1`` to within that tolerance and rounding. Then the product is as exact as the joint path's
``exp``: where ``e^{-q/λ}`` is subnormal or zero (``q/λ > 708``) the true ``z`` is below
``e^-708``, under the floor, so the floor can only raise a term, by at most ``e^-650``, as the joint
path's floor does; elsewhere it is a product of two normal numbers. The sums' check and its bound
are the joint path's. The first sweep whose sums fail it is redone in log space from the run's last
iterate, and the run stays in log space from then on.

float32 always sweeps in log space: once its shift sits 80 below the max (sums up to ``e^80``),
``e^{-q/λ}`` underflows (``q/λ > 87``) where the product it should give is still far above the
floor, and the floor would then lower a term instead of raising it (a wrong fixed point, with no
check to see it). Its ``exp`` is cheap anyway: on 4 agents × 7×7 the linear sweeps took as long.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._cpu_kernels import exp_, log_into
from ._operator import JOINT_EXP_FLOOR, JOINT_SAFE_LOG_SUM, Buffers, _joint_linear
from ._problem import FirstExitProblem


class LinearSweeps:
    """The linear iterate of a fixed-point run, started from its ``log_z``: each ``step()`` gives the
    run's next iterate, or ``None`` where its sums cannot be trusted (then the run sweeps in log
    space from its last iterate, and this object is spent)."""

    @classmethod
    def start(cls, problem: FirstExitProblem, log_z: Tensor, buffers: Buffers, any_neg_inf: bool) -> LinearSweeps | None:
        """The linear iterate of a run from ``log_z``, or ``None`` where the run must sweep in log
        space from the start: some state is ``-inf``, or the dtype is not float64."""
        return None if any_neg_inf or log_z.dtype != torch.float64 else cls(problem, log_z, buffers)

    def __init__(self, problem: FirstExitProblem, log_z: Tensor, buffers: Buffers):
        self.problem, self.buffers = problem, buffers
        floor = JOINT_EXP_FLOOR[torch.float64]
        self.floor, self.safe = math.exp(floor), math.exp(JOINT_SAFE_LOG_SUM[torch.float64])
        self.shift = log_z.amax(tuple(range(1, log_z.ndim)), keepdim=True)
        self.z = exp_(torch.sub(log_z, self.shift, out=buffers.take(log_z)).clamp_min_(floor))
        self.weight = problem.neg_q_over_lam.exp()
        self.boundary_z = (problem.boundary_log_z - self.shift.view(problem.n_tasks, 1)).exp().clamp_min_(self.floor)

    def step(self) -> Tensor | None:
        problem, buffers = self.problem, self.buffers
        sums = _joint_linear(self.z, problem.passive, 1, buffers)
        self.z = None  # handed to the product
        if not sums.amin().item() >= self.safe:  # NaN fails too
            buffers.give(sums)
            return None
        new = log_into(sums, buffers.take(sums)).add_(self.shift).add_(problem.neg_q_over_lam)
        new.view(problem.n_tasks, -1).index_copy_(1, problem.boundary_index, problem.boundary_log_z)
        self.z = sums.mul_(self.weight).clamp_min_(self.floor)
        self.z.view(problem.n_tasks, -1).index_copy_(1, problem.boundary_index, self.boundary_z)
        return new
