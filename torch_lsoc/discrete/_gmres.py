"""Restarted GMRES, batched over tasks: each row of ``b (F, n)`` is its own linear system."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

# A restart cycle that leaves the worst residual above this fraction of its start has stagnated.
STAGNATION = 0.99


def _givens(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    r = torch.hypot(a, b)
    safe = r > 0
    c = torch.where(safe, a / torch.where(safe, r, 1), torch.ones_like(a))
    s = torch.where(safe, b / torch.where(safe, r, 1), torch.zeros_like(b))
    return c, s


def gmres(
    apply_a: Callable[[Tensor], Tensor],
    b: Tensor,
    *,
    rtol: float,
    restart: int = 30,
    max_matvecs: int = 10_000,
    x0: Tensor | None = None,
) -> tuple[Tensor, int, Tensor]:
    """Solve ``A x = b`` for every row of ``b (F, n)`` by GMRES(restart).

    Returns ``(x (F, n), matvecs, relative residual (F,))``; stops when every row has
    ``‖b - A x‖ ≤ rtol ‖b‖``, after ``max_matvecs`` applications of ``A`` (batched, so one
    application serves all rows), or when a restart cycle no longer reduces the worst residual
    (round-off). Classical Gram–Schmidt with one re-orthogonalisation.
    """
    n_rows = b.shape[0]
    x = torch.zeros_like(b) if x0 is None else x0.clone()
    b_norm = b.norm(dim=1).clamp_min(torch.finfo(b.dtype).tiny)
    matvecs = 0
    rel = torch.full((n_rows,), float("inf"), dtype=b.dtype, device=b.device)
    while True:
        r = b - apply_a(x) if matvecs or x0 is not None else b.clone()
        beta = r.norm(dim=1)
        previous, rel = rel, beta / b_norm
        worst = rel.masked_fill(rel <= rtol, 0).max()
        if bool((rel <= rtol).all()) or matvecs >= max_matvecs or worst > STAGNATION * previous.max():
            return x, matvecs, rel
        m = min(restart, max_matvecs - matvecs)
        basis = b.new_zeros(m + 1, *b.shape)
        basis[0] = r / beta.clamp_min(torch.finfo(b.dtype).tiny)[:, None]
        hess = b.new_zeros(n_rows, m + 1, m)
        cs, sn = b.new_zeros(n_rows, m), b.new_zeros(n_rows, m)
        g = b.new_zeros(n_rows, m + 1)
        g[:, 0] = beta
        for j in range(m):
            w = apply_a(basis[j])
            matvecs += 1
            h = torch.einsum("ifn,fn->fi", basis[: j + 1], w)
            w = w - torch.einsum("ifn,fi->fn", basis[: j + 1], h)
            h2 = torch.einsum("ifn,fn->fi", basis[: j + 1], w)
            w = w - torch.einsum("ifn,fi->fn", basis[: j + 1], h2)
            h = h + h2
            w_norm = w.norm(dim=1)
            basis[j + 1] = torch.where(w_norm[:, None] > 0, w / w_norm.clamp_min(torch.finfo(b.dtype).tiny)[:, None], 0)
            col = torch.cat([h, w_norm[:, None]], dim=1)
            for i in range(j):
                a_i, b_i = col[:, i].clone(), col[:, i + 1].clone()
                col[:, i] = cs[:, i] * a_i + sn[:, i] * b_i
                col[:, i + 1] = -sn[:, i] * a_i + cs[:, i] * b_i
            cs[:, j], sn[:, j] = _givens(col[:, j], col[:, j + 1])
            col[:, j] = cs[:, j] * col[:, j] + sn[:, j] * col[:, j + 1]
            col[:, j + 1] = 0
            hess[:, : j + 2, j] = col
            g[:, j + 1] = -sn[:, j] * g[:, j]
            g[:, j] = cs[:, j] * g[:, j]
            if bool((g[:, j + 1].abs() <= rtol * b_norm).all()):
                m = j + 1
                break
        y = _back_substitute(hess[:, :m, :m], g[:, :m])
        x = x + torch.einsum("ifn,fi->fn", basis[:m], y)


def _back_substitute(upper: Tensor, rhs: Tensor) -> Tensor:
    """Solve the batched upper-triangular systems, treating zero pivots (converged rows) as 0."""
    diag = torch.diagonal(upper, dim1=1, dim2=2)
    safe_upper = upper + torch.diag_embed((diag == 0).to(upper.dtype))
    y = torch.linalg.solve_triangular(safe_upper, rhs.unsqueeze(-1), upper=True).squeeze(-1)
    return torch.where(diag == 0, 0, y)
