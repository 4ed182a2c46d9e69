"""Grid worlds: cells ``(r, c)`` with 1-based rows and columns, flat index ``cols·(r-1) + (c-1)``."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor

from .._validate import is_integer
from ..discrete import GridStencil


class GridWorld:
    """A ``rows × cols`` grid with optional obstacle cells.

    Args:
        rows, cols: grid size.
        obstacles: cells ``(r, c)`` (1-based) that carry the obstacle cost.
    """

    def __init__(self, rows: int, cols: int, obstacles: Iterable[Iterable[int]] = ()):
        if not (is_integer(rows) and is_integer(cols)) or rows < 1 or cols < 1:
            raise ValueError(f"a grid needs integer rows, cols >= 1, got {rows!r}×{cols!r}")
        self.rows, self.cols = int(rows), int(cols)
        self.obstacles = tuple(self.check_cell(c, "obstacle") for c in obstacles)

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    def check_cell(self, cell: Iterable[int], what: str = "cell") -> tuple[int, int]:
        """``(r, c)`` as ints; a cell outside the grid, or not of two integers (``[3.9, 2]`` is not
        cell ``(3, 2)``), is a ``ValueError``."""
        if not isinstance(cell, Iterable) or isinstance(cell, str):
            raise ValueError(f"{what} {cell!r} must be two integers (row, col)")
        values = list(cell)
        if not all(map(is_integer, values)):
            raise ValueError(f"{what} {values} must be two integers (row, col)")
        rc = tuple(int(v) for v in values)
        if len(rc) != 2 or not (1 <= rc[0] <= self.rows and 1 <= rc[1] <= self.cols):
            raise ValueError(f"{what} {list(cell)} is outside the {self.rows}×{self.cols} grid (rows and columns are 1-based)")
        return rc

    def index(self, cell: Iterable[int]) -> int:
        """Flat index of a 1-based cell ``(r, c)``."""
        r, c = self.check_cell(cell)
        return self.cols * (r - 1) + (c - 1)

    def cell(self, index: int) -> tuple[int, int]:
        """1-based ``(r, c)`` of a flat index ``0..S-1``; another index is a ``ValueError``."""
        if not is_integer(index) or not 0 <= index < self.n_cells:
            raise ValueError(f"cell index {index!r} is not a flat index of the {self.rows}×{self.cols} grid (0..{self.n_cells - 1})")
        index = int(index)
        return index // self.cols + 1, index % self.cols + 1

    def coordinates(self, dtype=None, device=None) -> Tensor:
        """``(S, 2)`` 1-based ``(r, c)`` of every cell, in ``dtype`` (torch's default without one)."""
        idx = torch.arange(self.n_cells, device=device)
        return torch.stack([idx // self.cols + 1, idx % self.cols + 1], dim=1).to(dtype or torch.get_default_dtype())

    def obstacle_mask(self, device=None) -> Tensor:
        """``(S,)`` bool, True on obstacle cells."""
        mask = torch.zeros(self.n_cells, dtype=torch.bool, device=device)
        for cell in self.obstacles:
            mask[self.index(cell)] = True
        return mask

    def wind(self, dtype=None, device=None) -> Tensor:
        """``(S, S)`` passive "wind": uniform over the cell itself and its 4-neighbours in the grid
        (``dtype``: torch's default without one)."""
        coords = self.coordinates(torch.long, device)
        dist = (coords[:, None, :] - coords[None, :, :]).abs().sum(-1)
        adjacent = (dist <= 1).to(dtype or torch.get_default_dtype())
        return adjacent / adjacent.sum(1, keepdim=True)

    def wind_factor(self, dtype=None, device=None) -> GridStencil:
        """The wind as a :class:`GridStencil`: its mode products are 5 shifted multiply-adds."""
        return GridStencil(self.wind(dtype, device), self.rows, self.cols)
