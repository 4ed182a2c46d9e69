"""Exact policy evaluation: the expected cost-to-go of a joint policy, by a linear solve.

``V(x̄) = q(x̄) + λ KL(u(·|x̄) ‖ p̄(·|x̄)) + Σ_x̄' u(x̄'|x̄) V(x̄')`` on the interior, ``V = h`` on
the boundary. ``V = +inf`` where, with positive probability, the policy reaches a forbidden exit
(``h = +inf``) or never exits: it reaches an interior state from which it cannot reach the
boundary (one where it is undefined, no successor with ``u > 0``, or a set of interior states it
never leaves), as a first-exit cost is infinite where no exit is reachable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import check_like, tolerance
from ._expectation import evaluation_operator, linear_expectation, policy_expectation
from ._gmres import gmres
from ._passive import as_passive
from ._problem import check_lam, check_state_tensor, make_problem
from ._support import leading_to


@dataclass(frozen=True)
class PolicyValue:
    """``value (F, S_1..S_k)``: expected cost-to-go; ``matvecs``; ``residual``: the relative
    Bellman-evaluation residual ``max |V - (c + E_u V)| / (1 + |V|)`` over finite states;
    ``linear_residual``: the worst task's relative residual ``‖b - A v‖ / ‖b‖`` of the linear
    solve (GMRES and its refinement step); ``converged``: ``linear_residual <= rtol``. An
    unconverged value is returned, not raised: check ``converged`` before using ``value``."""

    value: Tensor
    matvecs: int
    residual: float
    linear_residual: float
    converged: bool


def _infinite_cost_states(potential: Tensor, passive, boundary: Tensor, h: Tensor) -> Tensor:
    """States from which the policy reaches, with positive probability, a forbidden exit or a state
    from which it cannot reach the boundary: ``(F, *S)``. Exact, on the policy's support (bool masks)."""
    allowed = torch.isfinite(potential)  # the successors the policy moves to (u > 0)
    trapped = ~boundary & ~leading_to(boundary.expand(potential.shape), ~boundary, passive, allowed)
    return leading_to((boundary & torch.isinf(h)) | trapped, ~boundary, passive, allowed)


def evaluate_policy(
    policy_log_z: Tensor, P, q: Tensor, boundary: Tensor, h: Tensor, lam: float = 1.0, *, rtol: float | None = None, max_matvecs: int = 20_000
) -> PolicyValue:
    """Evaluate the desirability policies ``u^f ∝ p̄ exp(policy_log_z^f)`` under final costs ``h``.

    Args:
        policy_log_z: ``(F, S_1..S_k)`` or ``(S_1..S_k)``: e.g. a solved or composite ``log_z``.
        P, q, boundary, lam: the problem, as for :func:`solve`.
        h: ``(F, S_1..S_k)`` or ``(S_1..S_k)`` final costs the policies are charged (broadcast).
        rtol: relative residual the linear solve must reach (default 1e-13 in float64, 1e-6 in
            float32); max_matvecs: its budget of operator applications per GMRES call.
    Returns:
        :class:`PolicyValue` with ``value (F, S_1..S_k)``; ``converged`` is False when the
        budget ran out (or GMRES stagnated) before ``rtol``.
    """
    problem = make_problem(P, q, boundary, h, lam)
    passive, shape = problem.passive, problem.state_shape
    check_like(policy_log_z, "policy_log_z", q.dtype, q.device)
    potential = policy_log_z if policy_log_z.ndim == len(shape) + 1 else policy_log_z.unsqueeze(0)
    if tuple(potential.shape[1:]) != shape or bool(torch.isnan(potential).any()) or bool((potential == math.inf).any()):
        raise ValueError(f"policy_log_z must be (F, *{shape}) without NaN or +inf, got {tuple(policy_log_z.shape)}")
    # u ∝ p̄ e^φ is the same policy for φ - max φ <= 0, whose KL term below is exact state by state;
    # unshifted, E_u[φ] and log G[e^φ] (both ~φ) cancelled to an error ~ ε |φ| (3e-7 at φ ~ 10^4).
    potential = potential - torch.nan_to_num(potential.amax(tuple(range(1, potential.ndim)), keepdim=True), neginf=0.0)
    h = torch.where(boundary, h if h.ndim == len(shape) + 1 else h.unsqueeze(0), 0)
    if potential.shape[0] != h.shape[0] and 1 not in (potential.shape[0], h.shape[0]):
        raise ValueError(f"policy_log_z holds {potential.shape[0]} tasks and h {h.shape[0]}: give as many of each, or one of either")
    n_tasks = max(potential.shape[0], h.shape[0])
    potential, h = potential.expand(n_tasks, *shape), h.expand(n_tasks, *shape)
    infinite = _infinite_cost_states(potential, passive, boundary, h)
    active = (~boundary & ~infinite).reshape(n_tasks, -1)
    expect, normaliser = policy_expectation(potential, passive)
    # KL = E_u[φ] - log G[e^φ], with E_u[-φ] of a non-negative g, which keeps its relative precision
    # state by state (a negative g is shifted by the task's max |φ|: an error ε max |φ| everywhere).
    kl = -expect(torch.where(torch.isfinite(potential), -potential, 0)) - normaliser
    exit_cost = torch.where(boundary & ~infinite, h, 0)
    rhs = torch.where(active, (q + problem.lam * kl + expect(exit_cost)).reshape(n_tasks, -1), 0)

    apply = evaluation_operator(linear_expectation(potential, normaliser, passive) or expect, (n_tasks, *shape), active)
    rtol = tolerance("evaluate", q.dtype) if rtol is None else rtol
    interior_value, matvecs, first = gmres(apply, rhs, rtol=rtol, max_matvecs=max_matvecs)
    # One step of iterative refinement against the exact residual; its right-hand side is the
    # first solve's residual, so the two relative residuals multiply.
    correction, more, second = gmres(apply, rhs - apply(interior_value), rtol=1e-3, max_matvecs=max_matvecs)
    linear_residual = float((first * torch.minimum(second, torch.ones_like(second))).max())
    interior_value = interior_value + correction
    value = torch.where(active, interior_value, 0).reshape(n_tasks, *shape)
    value = torch.where(boundary, h, value)
    value = torch.where(infinite, math.inf, value)
    finite = active.reshape(n_tasks, *shape)
    residual_vec = (value - q - problem.lam * kl - expect(torch.where(infinite, 0, value))).abs() / (1 + value.abs())
    residual = float(torch.where(finite, residual_vec, 0).max())
    return PolicyValue(value, matvecs + more, residual, linear_residual, linear_residual <= rtol)


def evaluate_matrix_policy(U: Tensor, P, q: Tensor, boundary: Tensor, h: Tensor, lam: float = 1.0, rtol: float | None = None) -> PolicyValue:
    """Evaluate any joint policy given as a dense ``(n, n)`` row-stochastic matrix over flat joint
    states (small problems), by a dense direct solve: a :class:`PolicyValue` like
    :func:`evaluate_policy`'s (``matvecs`` 0; ``linear_residual`` the solve's own relative residual,
    ``converged`` when it is at most ``rtol``, by default the dtype's ``evaluate`` tolerance).

    ``u`` must be absolutely continuous w.r.t. ``p̄`` (else the KL cost is infinite: an error).
    """
    lam = check_lam(lam)
    passive = as_passive(P)
    shape, n = passive.state_shape, passive.n_states
    check_state_tensor(q, "q", shape)
    if U.shape != (n, n):
        raise ValueError(f"U must be ({n}, {n}), got {tuple(U.shape)}")
    check_like(U, "U", q.dtype, q.device)
    if not bool(torch.isfinite(U).all()):
        raise ValueError("U has NaN or infinite entries: it must be row-stochastic and non-negative")
    problem = make_problem(passive, q, boundary, h, lam)
    dense_p = passive.dense()
    b = boundary.reshape(-1)
    if bool(((U > 0) & (dense_p == 0))[~b].any()):
        raise ValueError("U moves where the passive dynamics cannot (u not ≪ p): its KL cost is infinite")
    if bool(((U.sum(1) - 1).abs() > tolerance("row_sum", U.dtype))[~b].any()) or bool((U < 0).any()):
        raise ValueError("U must be row-stochastic and non-negative on interior states")
    log_ratio = torch.where(U > 0, (U / torch.where(dense_p > 0, dense_p, 1)).log(), 0)
    cost = q.reshape(-1) + lam * (U * log_ratio).sum(1)
    h_flat = -lam * problem.log_z_boundary.reshape(problem.n_tasks, -1)  # +inf at a forbidden exit
    interior = ~b
    # Solved only where the policy exits with probability 1 and cannot reach a forbidden exit:
    # elsewhere V = +inf exactly (an exit term 0 · inf of a policy that never enters it read NaN and
    # spread through the solve; a set of states it never leaves makes the system singular).
    # One batched solve: each task's other states are identity rows, decoupled from the rest.
    moves = U > 0
    trapped = interior & ~_reaching(moves, interior, b[None])  # (1, n): states the policy never exits from
    infinite = _reaching(moves, interior, (b & torch.isinf(h_flat)) | trapped)  # (F, n)
    solved = (interior & ~infinite)[:, interior]  # (F, n_I)
    exit_cost = torch.where(b & ~infinite, h_flat, 0)[:, b]  # (F, n_B)
    couple = solved[:, :, None] & solved[:, None, :]
    eye = torch.eye(int(interior.sum()), dtype=q.dtype, device=q.device)
    A = eye - torch.where(couple, U[interior][:, interior], 0)
    rhs = torch.where(solved, cost[interior] + exit_cost @ U[interior][:, b].T, 0)
    v = torch.linalg.solve(A, rhs)
    gap = (A @ v.unsqueeze(-1)).squeeze(-1) - rhs
    linear = float((gap.norm(dim=1) / rhs.norm(dim=1).clamp_min(torch.finfo(q.dtype).tiny)).max()) if v.numel() else 0.0
    value = torch.where(b, h_flat, 0)
    value[:, interior] = torch.where(solved, v, math.inf)
    inner = value[:, interior]
    # Solved states put no probability on infinite ones: their V enters the expectation as 0.
    expected = torch.where(torch.isinf(value), 0, value) @ U[interior].T
    bellman = (inner - cost[interior] - expected).abs() / (1 + inner.abs())
    bellman = torch.where(torch.isfinite(inner), bellman, 0)  # over finite states, as evaluate_policy's
    rtol = tolerance("evaluate", q.dtype) if rtol is None else rtol
    return PolicyValue(value.reshape(problem.n_tasks, *shape), 0, float(bellman.max()), linear, linear <= rtol)


def _reaching(moves: Tensor, interior: Tensor, targets: Tensor) -> Tensor:
    """``targets (F, n)`` and, per task, the interior states from which ``moves (n, n)`` (bool,
    ``x → x'``) lead to them."""
    reached = targets
    while True:
        new = reached | (interior & (moves & reached[:, None, :]).any(2))
        if bool((new == reached).all()):
            return reached
        reached = new
