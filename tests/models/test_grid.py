"""Grid worlds take integers as integers: nothing is truncated."""

import math

import pytest
import torch

from torch_lsoc.models import GridWorld


def test_integral_values_are_cells_and_anything_else_is_refused():
    grid = GridWorld(5.0, 5, obstacles=[[3, 2.0], torch.tensor([4, 3])])
    assert (grid.rows, grid.cols, grid.obstacles) == (5, 5, ((3, 2), (4, 3)))
    for args, message in (
        ((5.7, 5), r"a grid needs integer rows, cols >= 1, got 5.7×5"),
        ((True, 5), r"a grid needs integer rows, cols >= 1, got True×5"),
        ((0, 5), r"a grid needs integer rows, cols >= 1, got 0×5"),
    ):
        with pytest.raises(ValueError, match=message):
            GridWorld(*args)
    for cell in ([3.9, 2], [3, math.nan], [2, math.inf]):
        with pytest.raises(ValueError, match=r"obstacle \[.*\] must be two integers \(row, col\)"):
            GridWorld(5, 5, obstacles=[cell])
    with pytest.raises(ValueError, match=r"start \[5.5, 1\] must be two integers"):
        grid.check_cell([5.5, 1], "start")
