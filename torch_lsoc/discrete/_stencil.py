"""Grid-stencil passive factors: an agent that stays or moves to one of its 4 neighbour cells.

On a ``rows × cols`` grid with flat index ``cols·r + c`` the successors of a cell are itself and
the cells at flat offsets ``-cols, +cols, -1, +1``. The factor keeps one weight per cell and move,
``weights[d, x] = p(x + offset_d | x)`` (zero where the move leaves the grid or the matrix gives
it probability 0: walls and blocked cells are folded into the weights), so a mode product is 5
shifted multiply-adds along the agent's axis: no gathers, no ``(S, S)`` matmul.

A weight that is zero multiplies a finite number (the fast path's ``exp`` is floored) and its
log-weight is ``-inf`` (the exact path), so a shifted read that wraps into the previous or next
row contributes exactly nothing.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._cpu_kernels import exp_, log_
from ._passive import PassiveFactor

# (row, col) steps of the 5 moves, in the order of ``GridStencil.weights``: stay, up, down, left, right.
MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))


def shifted(offset: int, n: int) -> tuple[slice, slice]:
    """``(out, src)`` slices along an axis of length ``n`` such that ``out`` position ``x`` reads
    ``src`` position ``x + offset``."""
    if offset >= 0:
        return slice(0, n - offset), slice(offset, n)
    return slice(-offset, n), slice(0, n + offset)


class GridStencil(PassiveFactor):
    """One grid agent's passive transitions ``p(x'|x)``, supported on itself and its 4 neighbours.

    Everything a :class:`PassiveFactor` offers (successor lists, ``dense()``) plus the stencil
    weights that the mode products use.

    Args:
        matrix: ``(S, S)`` row-stochastic tensor with ``S = rows · cols``; ``p(x'|x) > 0`` only
            where ``x'`` is ``x`` or a 4-neighbour of ``x`` inside the grid.
        rows, cols: the grid's size (flat cell index ``cols·r + c``, 0-based here).
    """

    def __init__(self, matrix: Tensor, rows: int, cols: int):
        super().__init__(matrix)
        rows, cols = int(rows), int(cols)
        if rows * cols != self.n_states:
            raise ValueError(f"a {rows}×{cols} grid has {rows * cols} cells, but P is ({self.n_states}, {self.n_states})")
        self.rows, self.cols = rows, cols
        dense = self.dense()
        cells = torch.arange(self.n_states, device=self.device)
        r, c = cells // cols, cells % cols
        weights = torch.zeros(len(MOVES), self.n_states, dtype=self.dtype, device=self.device)
        covered = torch.zeros_like(dense, dtype=torch.bool)
        for d, (dr, dc) in enumerate(MOVES):
            inside = (r + dr >= 0) & (r + dr < rows) & (c + dc >= 0) & (c + dc < cols)
            source = cells[inside]
            target = source + dr * cols + dc
            weights[d, source] = dense[source, target]
            covered[source, target] = True
        outside = (dense > 0) & ~covered
        if bool(outside.any()):
            i, j = outside.nonzero()[0].tolist()
            raise ValueError(
                f"P[{i}, {j}] = {dense[i, j].item():.3g} moves cell {divmod(i, cols)} to {divmod(j, cols)} (0-based), "
                "which is neither the cell nor a 4-neighbour: use PassiveFactor for this matrix"
            )
        self._set_weights(weights)

    def _set_weights(self, weights: Tensor) -> None:
        self.weights = weights.unsqueeze(-1)  # (5, S, 1): broadcasts over a mode's trailing axes
        self.log_weights = self.weights.log()  # -inf where a move is impossible
        offsets = [dr * self.cols + dc for dr, dc in MOVES]
        # Moves with probability 0 everywhere (a 1-row grid has no up or down) are skipped.
        self.moves = tuple((d, offsets[d]) for d in range(1, len(MOVES)) if bool((weights[d] > 0).any()))

    def to(self, device=None, dtype=None) -> GridStencil:
        clone = super().to(device=device, dtype=dtype)
        clone._set_weights(self.weights.squeeze(-1).to(device=clone.device, dtype=clone.dtype))
        return clone

    def linear_product(self, e: Tensor, out: Tensor) -> Tensor:
        """``out[:, x, :] = Σ_d weights[d, x] · e[:, x + offset_d, :]`` for ``e, out (p, S, q)``."""
        n = self.n_states
        torch.mul(e, self.weights[0], out=out)
        for d, offset in self.moves:
            dst, src = shifted(offset, n)
            out[:, dst].addcmul_(e[:, src], self.weights[d, dst])
        return out

    def log_product(self, v: Tensor, out: Tensor, m: Tensor, t: Tensor) -> Tensor:
        """Exact ``out[:, x, :] = logsumexp_d (log weights[d, x] + v[:, x + offset_d, :])`` for
        ``v, out (p, S, q)``; ``m``, ``t`` are scratch of the same shape. ``-inf`` where every
        term is ``-inf``."""
        n = self.n_states
        lw = self.log_weights
        torch.add(v, lw[0], out=m)
        for d, offset in self.moves:
            dst, src = shifted(offset, n)
            torch.add(v[:, src], lw[d, dst], out=t[:, dst])
            torch.maximum(m[:, dst], t[:, dst], out=m[:, dst])
        torch.nan_to_num_(m, neginf=0.0)  # no finite term: any finite shift gives exp(-inf) = 0
        exp_(torch.add(v, lw[0], out=out).sub_(m))
        for d, offset in self.moves:
            dst, src = shifted(offset, n)
            tt = exp_(torch.add(v[:, src], lw[d, dst], out=t[:, dst]).sub_(m[:, dst]))
            out[:, dst].add_(tt)
        return log_(out).add_(m)
