"""Which joint states have a successor in a mask: against the dense joint matrix, for general and stencil factors."""

import pytest
import torch

from torch_lsoc.discrete import GridStencil, KroneckerPassive, _support
from torch_lsoc.discrete._support import successor_in
from torch_lsoc.models import GridWorld

from .oracles import random_stochastic


def per_mode(mask, passive):
    """The mode-by-mode path (what the per-mode exact repair calls) on its own."""
    for a, factor in enumerate(passive.factors):
        mask = _support.any_successor(mask, factor, mask.ndim - len(passive.factors) + a)
    return mask


@pytest.mark.parametrize("path", ["joint support GEMMs", "per-mode support matmul", "gathers and stencil shifts"])
def test_successor_in_is_the_dense_supports_or(path, monkeypatch):
    successor_in = _support.successor_in if path == "joint support GEMMs" else per_mode
    if path == "gathers and stencil shifts":  # the path of large masks
        monkeypatch.setattr(_support, "SUPPORT_DENSE_MAX_ELEMENTS", 0)
    g = torch.Generator().manual_seed(5)
    wind = GridWorld(3, 4, obstacles=[(2, 2)]).wind(torch.float64)
    factors = [random_stochastic(5, density=0.3, generator=g), GridStencil(wind, 3, 4)]
    passive = KroneckerPassive(factors)
    dense = passive.dense() > 0  # (60, 60): successors of every flat joint state
    for trial in range(4):
        mask = torch.rand(2, 5, 12, generator=g) < 0.1 * (trial + 1)
        expected = (dense.float() @ mask.reshape(2, -1).T.float()).T > 0  # any successor in the mask
        assert torch.equal(successor_in(mask, passive), expected.reshape(2, 5, 12))
        assert torch.equal(successor_in(mask[0], passive), expected[0].reshape(5, 12))  # no lead axis
    three = KroneckerPassive([factors[1], factors[0], factors[1]])  # the rotation through three modes
    mask = torch.rand(3, 12, 5, 12, generator=g) < 0.05
    expected = (three.dense().float() @ mask.reshape(3, -1).T.float()).T > 0
    assert torch.equal(successor_in(mask, three), expected.reshape(3, 12, 5, 12))


def test_the_support_matrix_keeps_an_edge_whose_probability_underflows_in_dense():
    """An edge of probability e^-800 is a successor: reachability must not lose it to exp's underflow."""
    from torch_lsoc.discrete import PassiveFactor
    from torch_lsoc.discrete._support import support_matrix

    factor = PassiveFactor.from_lists(torch.tensor([[0, 1], [1, 1]]), torch.tensor([[0.0, -800.0], [0.0, -torch.inf]], dtype=torch.float64))
    assert factor.dense()[0, 1] == 0  # exp(-800) underflows
    assert support_matrix(factor).tolist() == [[1.0, 1.0], [0.0, 1.0]]
    mask = torch.tensor([[False, True]])
    assert successor_in(mask, KroneckerPassive([factor])).tolist() == [[True, True]]


def test_a_moved_factor_builds_its_support_again():
    from torch_lsoc.discrete import PassiveFactor
    from torch_lsoc.discrete._support import support_matrix

    factor = PassiveFactor(torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64))
    before = support_matrix(factor)
    moved = factor.to(dtype=torch.float32)
    assert "_support" not in moved.__dict__ and torch.equal(support_matrix(moved), before)


def test_primitive_factors():
    """Strongly connected with a self-loop: some power of the support is positive everywhere."""
    from torch_lsoc.discrete import PassiveFactor
    from torch_lsoc.discrete._support import primitive

    f64 = torch.float64
    cycle = torch.roll(torch.eye(3, dtype=f64), 1, dims=1)  # 0 → 1 → 2 → 0
    cases = {
        "grid wind with an obstacle": (GridStencil(GridWorld(3, 4, obstacles=[(2, 2)]).wind(f64), 3, 4), True),
        "random, with a self-loop and a cycle": (PassiveFactor(random_stochastic(6, generator=torch.Generator().manual_seed(0))), True),
        "a cycle with no self-loop (periodic)": (PassiveFactor(cycle), False),
        "a cycle with one self-loop": (PassiveFactor(torch.tensor([[0.5, 0.5, 0], [0, 0, 1], [1, 0, 0]], dtype=f64)), True),
        "an absorbing state": (PassiveFactor(torch.tensor([[1.0, 0], [0.5, 0.5]], dtype=f64)), False),
        "reached from state 0, not back": (PassiveFactor(torch.tensor([[0.5, 0.5, 0], [0, 0.5, 0.5], [0, 0, 1]], dtype=f64)), False),
        "two closed blocks": (PassiveFactor(torch.block_diag(*[torch.full((2, 2), 0.5, dtype=f64)] * 2)), False),
    }
    for name, (factor, expected) in cases.items():
        assert primitive(factor) is expected, name
        assert primitive(factor) is expected  # cached
    # A successor listed with log-probability -inf (padding, or from_lists) is no edge.
    listed = PassiveFactor.from_lists(torch.tensor([[0, 1], [0, 1]]), torch.tensor([[0.0, -torch.inf], [-0.7, -0.7]], dtype=f64))
    assert not primitive(listed)
