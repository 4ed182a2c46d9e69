"""Beyond the paper: exact generalisation to any final cost on the boundary.

Basis composition: one component per boundary state ``b`` (final cost 0 at ``b``, ``+inf`` at
every other boundary state). Any new final cost is then composed exactly with log-weights
``-h_new(b)/λ``, since ``Z_new = Σ_b exp(-h_new(b)/λ) Z^b``.
Fitted weights: the non-negative weights of given components that best reproduce a new final
cost on the boundary (a least-squares fit of ``Z`` relative to ``Z_new``, i.e. of ``h`` to first
order), with the fit residual.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._compose import compose_log_z
from ._problem import check_lam, check_state_tensor
from ._solve import Solution, solve


def boundary_basis_costs(boundary: Tensor, dtype=torch.float64) -> Tensor:
    """``(n_B, S_1..S_k)`` final costs: 0 at the ``b``-th boundary state, ``+inf`` elsewhere."""
    flat = boundary.reshape(-1).nonzero().squeeze(1)
    h = torch.full((flat.numel(), boundary.numel()), math.inf, dtype=dtype, device=boundary.device)
    h[torch.arange(flat.numel(), device=boundary.device), flat] = 0
    return h.reshape(flat.numel(), *boundary.shape)


def solve_basis(P, q: Tensor, boundary: Tensor, lam: float = 1.0, **solve_kwargs) -> Solution:
    """Solve the boundary basis: ``log_z (n_B, S_1..S_k)``, one component per boundary state.

    Interior states that cannot reach a given boundary state have ``log_z = -inf`` in that
    component (allowed here by construction).
    """
    for name, t in (("q", q), ("boundary", boundary)):  # read here before solve checks them
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    return solve(P, q, boundary, boundary_basis_costs(boundary, q.dtype), lam, allow_unreachable=True, **solve_kwargs)


def basis_log_weights(h_new: Tensor, boundary: Tensor, lam: float = 1.0) -> Tensor:
    """``(n_B,)`` log-weights ``-h_new(b)/λ`` of the basis components for a new final cost."""
    check_state_tensor(h_new, "h_new", tuple(boundary.shape))
    values = h_new[boundary]
    if bool(torch.isnan(values).any()) or bool((values == -math.inf).any()):
        raise ValueError("h_new must be finite or +inf on the boundary (no NaN or -inf)")
    return -values / check_lam(lam)


def compose_basis(basis_log_z: Tensor, h_new: Tensor, boundary: Tensor, lam: float = 1.0) -> Tensor:
    """Exact ``log_z (S_1..S_k)`` of the new final cost ``h_new`` from the basis solution."""
    return compose_log_z(basis_log_z, basis_log_weights(h_new, boundary, lam))


@dataclass(frozen=True)
class WeightFit:
    """Fitted non-negative composition weights.

    Attributes:
        log_weights: ``(F,)`` log of the fitted weights (``-inf`` for a zero weight).
        max_abs_error: ``max_b |h_fit(b) - h_new(b)|`` over boundary states where ``h_new`` is
            finite (``inf`` if the fit forbids one of them or allows a forbidden one).
        relative_residual: ``‖Z_fit / Z_new - 1‖₂ / √n`` over those states (what was minimised).
        h_fit: ``(S_1..S_k)`` the composite final cost of the fitted weights (boundary entries).
    """

    log_weights: Tensor
    max_abs_error: float
    relative_residual: float
    h_fit: Tensor


def fit_weights(h_components: Tensor, h_new: Tensor, boundary: Tensor, lam: float = 1.0) -> WeightFit:
    """Non-negative ``w`` minimising ``Σ_b (Σ_f w_f Z^f(b)/Z_new(b) - 1)²`` over the boundary.

    Args:
        h_components: ``(F, S_1..S_k)`` component final costs; ``h_new``: ``(S_1..S_k)``.
    Boundary states where ``h_new = +inf`` must get ``Z = 0``: components finite there are
    excluded from the fit.
    """
    lam = check_lam(lam)
    if h_components.ndim != boundary.ndim + 1 or tuple(h_components.shape[1:]) != tuple(boundary.shape):
        raise ValueError(f"h_components must be (F, *{tuple(boundary.shape)}), got {tuple(h_components.shape)}")
    hb = h_components[:, boundary]  # (F, n_B)
    nb = basis_log_weights(h_new, boundary, lam) * -lam  # h_new on the boundary
    forbidden = torch.isinf(nb)
    allowed = ~(torch.isfinite(hb) & forbidden).any(1)  # components that respect h_new's forbidden exits
    rows = ~forbidden
    log_a = (nb[rows][None, :] - hb[:, rows]) / lam  # log Z^f(b) / Z_new(b): (F, n_rows)
    log_a = torch.where(allowed[:, None], log_a, -math.inf)
    col_scale = log_a.amax(1)
    usable = torch.isfinite(col_scale)
    scaled = torch.where(usable[:, None], (log_a - torch.where(usable, col_scale, 0)[:, None]).exp(), 0).T
    w_scaled = nnls(scaled, torch.ones(scaled.shape[0], dtype=scaled.dtype, device=scaled.device))
    log_w = torch.where((w_scaled > 0) & usable, w_scaled.log() - torch.where(usable, col_scale, 0), -math.inf)
    h_fit_b = -lam * torch.logsumexp(log_w[:, None] - hb / lam, dim=0)
    err = torch.where(rows, (h_fit_b - nb).abs(), torch.where(torch.isinf(h_fit_b), 0.0, math.inf))
    residual = float((scaled @ w_scaled - 1).norm() / math.sqrt(max(1, scaled.shape[0])))
    h_fit = torch.zeros_like(h_new)
    h_fit[boundary] = h_fit_b
    return WeightFit(log_w, float(err.max()), residual, h_fit)


def nnls(A: Tensor, b: Tensor, max_iter: int | None = None) -> Tensor:
    """Lawson–Hanson active-set non-negative least squares ``min_{x≥0} ‖A x - b‖``; ``A (m, n)``.

    Raises ``RuntimeError`` when ``max_iter`` (default ``3n + 10``) outer iterations end before
    the optimality conditions hold: an unfinished fit is never returned as the answer.
    """
    n = A.shape[1]
    x = A.new_zeros(n)
    passive = torch.zeros(n, dtype=torch.bool, device=A.device)
    tol = 10 * torch.finfo(A.dtype).eps * float(A.abs().max().clamp_min(1)) * max(A.shape)
    budget = max_iter or 3 * n + 10
    for iteration in range(budget + 1):
        grad = A.T @ (b - A @ x)
        candidates = torch.where(~passive, grad, -math.inf)
        if not bool((candidates > tol).any()):
            return x
        if iteration == budget:
            raise RuntimeError(
                f"nnls did not converge in max_iter = {budget} iterations (largest gradient of a zero weight "
                f"{float(candidates.max()):.3g} > {tol:.3g}); pass a larger max_iter"
            )
        passive[int(candidates.argmax())] = True
        while True:
            z = A.new_zeros(n)
            z[passive] = torch.linalg.lstsq(A[:, passive], b[:, None]).solution.squeeze(1)
            if bool((z[passive] > 0).all()):
                x = z
                break
            shrinking = passive & (z <= 0)
            alpha = float((x[shrinking] / (x[shrinking] - z[shrinking])).min())
            x = x + alpha * (z - x)
            passive &= x > tol
            x = torch.where(passive, x, 0)
    raise AssertionError("the loop returns or raises at iteration == budget")
