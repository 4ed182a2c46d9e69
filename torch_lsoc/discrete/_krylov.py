"""Newton–Krylov (soft policy iteration) for the log-space Bellman equation.

``F(L) = T(L) - L`` with ``T(L) = -q/λ + log G[e^L]`` on the interior. ``T`` is convex and its
Jacobian is the policy ``Π_L(x̄'|x̄) ∝ p̄(x̄'|x̄) e^{L(x̄')}`` (softmax is the derivative of
logsumexp), so a Newton step solves the policy-evaluation system

    (I - Π_L) δ = T(L) - L   on the interior,    L ← L + δ,

by GMRES, applying ``Π_L`` in log space (:mod:`._expectation`): well scaled however far apart the
``log_z`` values are. From a sub-solution (``T(L) ≥ L``, e.g. any fixed-point iterate from
``-inf``) convexity keeps every iterate a sub-solution and ``δ ≥ 0``: the iterates rise
monotonically to the solution, quadratically near it, like policy iteration.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._expectation import evaluation_operator, signed_policy_expectation
from ._fixed_point import bellman_update, shift_rounding
from ._gmres import gmres
from ._operator import NO_PRODUCT, Buffers
from ._problem import FirstExitProblem

# Roundings of the dtype in one residual ``T(L) - L`` relative to ``1 + |L|`` (its log, sums,
# ``-q/λ`` and shift): slow float32 chains (exit times 40–11 000 steps) came out up to
# 3.3 ``ε max t`` from the solution, the floor below is at least 2.4× that.
ROUND_OFF_RESIDUAL = 8
# The exit times are needed to within this relative GMRES residual: the floor is an order of magnitude.
EXIT_TIME_RTOL = 0.1


class KrylovRun:
    """Newton steps from a settled fixed-point iterate.

    ``error_estimate`` is the last step's size ``|δ|``, the error of the iterate it corrected when
    GMRES solved the step exactly. A step GMRES solved only to relative residual ``r`` (its budget
    ran out, or it stagnated) is off the exact Newton step by about ``r |δ|``, so the estimate is
    ``|δ| / (1 - r)``: an inexact step never passes for convergence.

    Nor can a step below the dtype's round-off: the residual ``T(L) - L`` it solves for is
    computed to a few roundings ``ε`` (relative to ``1 + |L|``), and ``(I - Π)^{-1}`` carries that
    to the solution amplified by up to the longest expected time to exit under the policy, ``t``
    with ``(I - Π) t = 1``. :meth:`round_off` is that floor, ``ROUND_OFF_RESIDUAL ε max t``; the
    solver makes it part of the estimate it reports.
    """

    def __init__(self, problem: FirstExitProblem, log_z: Tensor, restart: int):
        self.problem = problem
        self.log_z = log_z
        self.restart = restart
        self.matvecs = 0
        self.history: list[float] = []
        self.error_estimate = math.inf
        self.buffers = Buffers()
        # How the last residual's product rounded: GMRES's products share the pool, on other inputs.
        self.residual_rounding = NO_PRODUCT
        self.above = problem.largest_boundary_log_z.reshape((-1,) + (1,) * len(problem.state_shape))

    def step(self, rtol: float, max_matvecs: int) -> float:
        """One Newton step; returns its relative size (the error of the previous iterate)."""
        problem, log_z = self.problem, self.log_z
        active = self._active()
        residual = torch.where(active, (bellman_update(problem, log_z, self.buffers) - log_z).reshape(active.shape), 0)
        self.residual_rounding = self.buffers.rounding
        delta, used, linear_residual = gmres(
            self._evaluation(active),
            residual,
            rtol=rtol,
            restart=self.restart,
            max_matvecs=max_matvecs,
        )
        self.matvecs += used
        # Lowered to every task's largest -h/λ, which bounds the solution from above: where the
        # policy's exit weights underflow, (I - Π) is singular to the dtype and GMRES's step can
        # land any distance above (measured: +6e11 at states whose solution is -6.7e4), where
        # every later correction is small relative to 1 + |log_z| and so passed for convergence.
        # A step cut by more than its own size (or round-off, where a solution lies on the bound)
        # is no Newton step: its size says nothing of the error.
        active = active.reshape(log_z.shape)
        stepped = log_z + delta.reshape(log_z.shape)
        excess = torch.where(active, stepped - self.above, 0).clamp_min_(0) / (1 + self.above.abs())
        new = torch.where(active, torch.minimum(stepped, self.above), log_z)
        delta = torch.where(active, new - log_z, 0)
        size = float((delta.abs() / (1 + new.abs())).flatten(1).amax(1).max())
        cut = float(excess.max()) > max(size, ROUND_OFF_RESIDUAL * torch.finfo(log_z.dtype).eps)
        self.log_z = new
        self.history.append(size)
        r = float(linear_residual.max())
        self.error_estimate = size / (1 - r) if r < 1 and not cut else math.inf
        return size

    def round_off(self, tol: float, max_matvecs: int) -> float:
        """The error floor of the present iterate in its dtype, ``ROUND_OFF_RESIDUAL ε max t`` (see the
        class). ``t`` is bounded by the costs alone where that bound keeps the floor within ``tol``
        (no operator application), else solved for by GMRES in at most ``max_matvecs`` applications
        (counted in ``matvecs``); where GMRES does not get there within them, the floor from the
        bound (``inf`` where some interior ``q`` is 0)."""
        # The residual's roundings: a few of the dtype's, and those of a shift far from the values (shift_rounding).
        eps = torch.finfo(self.log_z.dtype).eps
        per_residual = ROUND_OFF_RESIDUAL * eps + shift_rounding(self.problem, self.log_z, self.residual_rounding) - eps
        bounded = per_residual * self._exit_time_bound()
        if bounded <= tol:
            return bounded
        active = self._active()
        exit_time, used, r = gmres(self._evaluation(active), active.to(self.log_z.dtype), rtol=EXIT_TIME_RTOL,
                                   restart=self.restart, max_matvecs=max_matvecs)
        self.matvecs += used
        r = float(r.max()) if r.numel() else 0.0
        if r > EXIT_TIME_RTOL:
            return bounded
        # A GMRES residual r leaves t short by about r ‖t‖ at most: 1/(1 - r) covers it.
        worst = float(exit_time.abs().max()) if exit_time.numel() else 0.0
        return min(bounded, per_residual * worst / (1 - r))

    def _exit_time_bound(self) -> float:
        """An upper bound of the expected steps to exit under the policy of the solution, from
        its cost: ``V = -λ L ≥ q_min E[steps] + min h`` (the KL terms are ``≥ 0``), so
        ``E[steps] ≤ λ (max_b L_b - L) / q_min`` per task; ``inf`` where some interior ``q`` is 0."""
        problem, log_z = self.problem, self.log_z
        finite = problem.interior & torch.isfinite(log_z)
        if not bool(finite.any()):
            return 0.0
        if not problem.least_interior_q > 0:
            return math.inf
        lowest = log_z.masked_fill(~finite, math.inf).flatten(1).amin(1)
        return float((problem.lam * (problem.largest_boundary_log_z - lowest) / problem.least_interior_q).max())

    def _active(self) -> Tensor:
        """The flat ``(F, n)`` states the Newton step solves for: interior and finite."""
        return (self.problem.interior & torch.isfinite(self.log_z)).reshape(self.log_z.shape[0], -1)

    def _evaluation(self, active: Tensor):
        """``v ↦ (I - Π) v`` on ``active`` for the present iterate's policy ``Π``."""
        expect = signed_policy_expectation(self.log_z, self.problem.passive, self.buffers)[0]
        return evaluation_operator(expect, self.log_z.shape, active)
