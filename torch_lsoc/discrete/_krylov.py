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
from ._fixed_point import bellman_update
from ._gmres import gmres
from ._operator import Buffers
from ._problem import FirstExitProblem


class KrylovRun:
    """Newton steps from a settled fixed-point iterate.

    ``error_estimate`` is the last step's size ``|δ|``, the error of the iterate it corrected when
    GMRES solved the step exactly. A step GMRES solved only to relative residual ``r`` (its budget
    ran out, or it stagnated) is off the exact Newton step by about ``r |δ|``, so the estimate is
    ``|δ| / (1 - r)``: an inexact step never passes for convergence.
    """

    def __init__(self, problem: FirstExitProblem, log_z: Tensor, restart: int):
        self.problem = problem
        self.log_z = log_z
        self.restart = restart
        self.matvecs = 0
        self.history: list[float] = []
        self.error_estimate = math.inf
        self.buffers = Buffers()

    def step(self, rtol: float, max_matvecs: int) -> float:
        """One Newton step; returns its relative size (the error of the previous iterate)."""
        problem, log_z = self.problem, self.log_z
        n_tasks = log_z.shape[0]
        active = (problem.interior & torch.isfinite(log_z)).reshape(n_tasks, -1)
        residual = torch.where(active, (bellman_update(problem, log_z, self.buffers) - log_z).reshape(n_tasks, -1), 0)
        delta, used, linear_residual = gmres(
            evaluation_operator(signed_policy_expectation(log_z, problem.passive, self.buffers)[0], log_z.shape, active),
            residual,
            rtol=rtol,
            restart=self.restart,
            max_matvecs=max_matvecs,
        )
        self.matvecs += used
        delta = torch.where(active, delta, 0).reshape(log_z.shape)
        new = log_z + delta
        size = float((delta.abs() / (1 + new.abs())).flatten(1).amax(1).max())
        self.log_z = new
        self.history.append(size)
        r = float(linear_residual.max())
        self.error_estimate = size / (1 - r) if r < 1 else math.inf
        return size
