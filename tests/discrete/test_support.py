"""Which joint states have a successor in a mask: against the dense joint matrix, for general and stencil factors."""

import torch

from torch_lsoc.discrete import GridStencil, KroneckerPassive
from torch_lsoc.discrete._support import successor_in
from torch_lsoc.models import GridWorld

from .oracles import random_stochastic


def test_successor_in_is_the_dense_supports_or():
    g = torch.Generator().manual_seed(5)
    wind = GridWorld(3, 4, obstacles=[(2, 2)]).wind(torch.float64)
    factors = [random_stochastic(5, density=0.3, generator=g), GridStencil(wind, 3, 4)]
    passive = KroneckerPassive(factors)
    dense = passive.dense() > 0  # (60, 60): successors of every flat joint state
    for trial in range(4):
        mask = torch.rand(2, 5, 12, generator=g) < 0.1 * (trial + 1)
        expected = (dense.float() @ mask.reshape(2, -1).T.float()).T > 0  # any successor in the mask
        assert torch.equal(successor_in(mask, passive), expected.reshape(2, 5, 12))
