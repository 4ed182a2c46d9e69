"""Restarted GMRES, batched over tasks: each row of ``b (F, n)`` is its own linear system."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

# A restart cycle that leaves the worst residual above this fraction of its start has stagnated.
STAGNATION = 0.99
# Gram–Schmidt projects a second time when the first left less than this fraction of the new vector's norm.
REORTHOGONALISE = 0.7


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
    (round-off). Classical Gram–Schmidt, re-orthogonalised where the first pass cancelled much.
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
        done = rel <= rtol
        worst = rel.masked_fill(done, 0).max()
        if bool(done.all()) or matvecs >= max_matvecs or worst > STAGNATION * previous.max():
            return x, matvecs, rel
        # Rows that have converged sit the cycle out (a zero start vector: their x stays as it is).
        # Iterated on, a float32 residual of 1e-24 per entry had its norm underflow to 0, and
        # r / tiny overflowed the Hessenberg to NaN in that row's x.
        r, beta = torch.where(done[:, None], 0, r), torch.where(done, 0, beta)
        m = min(restart, max_matvecs - matvecs)
        # (F, m + 1, n): each task's vectors are rows of one matrix, so projections are plain bmm
        # (a (m + 1, F, n) basis made einsum copy it whole for every projection: most of a solve's time).
        basis = b.new_zeros(n_rows, m + 1, b.shape[1])
        basis[:, 0] = r / beta.clamp_min(torch.finfo(b.dtype).tiny)[:, None]
        hess = b.new_zeros(n_rows, m + 1, m)
        # The Givens rotations so far as one orthogonal matrix: each new column is rotated by one
        # batched matmul instead of j pairs of row updates (j small ops each, per step).
        rotations = torch.eye(m + 1, dtype=b.dtype, device=b.device).repeat(n_rows, 1, 1)
        g = b.new_zeros(n_rows, m + 1)
        g[:, 0] = beta
        for j in range(m):
            w = apply_a(basis[:, j])
            matvecs += 1
            # Row vectors times the basis, (F, 1, ·) @ (F, ·, ·): measured 4-10× faster on CPU than
            # the same products as matrix times column vector (a transposed gemv).
            done = basis[:, : j + 1]
            w_start = w.norm(dim=1)
            h = torch.bmm(w.unsqueeze(1), done.transpose(1, 2))
            w = w - torch.bmm(h, done).squeeze(1)
            w_norm = w.norm(dim=1)
            # The second pass only where the first cancelled much of w ("twice is enough", Kahan–
            # Parlett): each pass reads the whole basis twice, the bulk of a step's memory traffic.
            if bool((w_norm < REORTHOGONALISE * w_start).any()):
                h2 = torch.bmm(w.unsqueeze(1), done.transpose(1, 2))
                w = w - torch.bmm(h2, done).squeeze(1)
                h = h + h2
                w_norm = w.norm(dim=1)
            h = h.squeeze(1)
            basis[:, j + 1] = torch.where(w_norm[:, None] > 0, w / w_norm.clamp_min(torch.finfo(b.dtype).tiny)[:, None], 0)
            col = (rotations[:, : j + 2, : j + 2] @ torch.cat([h, w_norm[:, None]], dim=1).unsqueeze(-1)).squeeze(-1)
            c, s = _givens(col[:, j], col[:, j + 1])
            col[:, j] = c * col[:, j] + s * col[:, j + 1]
            col[:, j + 1] = 0
            hess[:, : j + 2, j] = col
            top, bottom = rotations[:, j].clone(), rotations[:, j + 1]
            rotations[:, j] = c[:, None] * top + s[:, None] * bottom
            rotations[:, j + 1] = -s[:, None] * top + c[:, None] * bottom
            g[:, j + 1] = -s * g[:, j]
            g[:, j] = c * g[:, j]
            if bool((g[:, j + 1].abs() <= rtol * b_norm).all()):
                m = j + 1
                break
        y = _back_substitute(hess[:, :m, :m], g[:, :m])
        x = x + torch.bmm(y.unsqueeze(1), basis[:, :m]).squeeze(1)


def _back_substitute(upper: Tensor, rhs: Tensor) -> Tensor:
    """Solve the batched upper-triangular systems, treating zero pivots (converged rows) as 0."""
    diag = torch.diagonal(upper, dim1=1, dim2=2)
    safe_upper = upper + torch.diag_embed((diag == 0).to(upper.dtype))
    y = torch.linalg.solve_triangular(safe_upper, rhs.unsqueeze(-1), upper=True).squeeze(-1)
    return torch.where(diag == 0, 0, y)
