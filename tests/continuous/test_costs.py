"""Running and final costs of the paper's continuous examples, and the composed final cost."""

import math

import torch

from torch_lsoc.compose import compose_final_cost
from torch_lsoc.continuous import (
    ComposedFinalCost,
    DistanceFinalCost,
    GoalDistanceCost,
    PairDistanceCost,
    QuadraticCost,
    QuadraticFinalCost,
    SumCost,
)

from .oracles import F64

X = torch.tensor([[10, 10, 0.3, 0, 10, 30, 0.3, 0, 13, 24, 0.3, 0]], dtype=F64)  # members 1, 2, 3 of Example 2


def test_paper_running_cost_terms():
    goal = GoalDistanceCost(3, [0, 2], [[35.0, 20.0], [10.0, 20.0]], [0.9, 2.0], [1.0, 0.0], dtype=F64)
    pair = PairDistanceCost(3, [[0, 1]], 1.5, 20.0, dtype=F64)
    d1 = math.hypot(25, 10)
    assert torch.allclose(goal(X), torch.tensor([0.9 * (d1 - 1.0) + 2.0 * 5.0], dtype=F64))
    assert torch.allclose(pair(X), torch.tensor([0.0], dtype=F64))
    assert torch.allclose(SumCost(goal, pair)(X), goal(X) + pair(X))


def test_distance_final_cost_per_task_and_member():
    targets = torch.tensor([[[35.0, 28.0]] * 3, [[35.0, 14.0]] * 3], dtype=F64)
    h = DistanceFinalCost(targets, scale=torch.tensor([2.0, 4.0], dtype=F64), offset=1.0, bonus=torch.tensor([0.0, 3.0], dtype=F64))
    out = h(X.expand(5, 12))
    assert out.shape == (2, 5)
    p = X[0].reshape(3, 4)[:, :2]
    for f in range(2):
        d = (p - targets[f]).norm(dim=-1)
        expected = ((h.scale[f] / 2) * (d - 1.0) + h.bonus[f]).sum()
        assert torch.allclose(out[f], expected.expand(5))


def test_quadratic_costs_and_composed_final_cost():
    x = torch.tensor([[1.0, 2.0], [0.0, -1.0]], dtype=F64)
    Q = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    assert torch.allclose(QuadraticCost(Q)(x), 0.5 * ((x @ Q) * x).sum(-1))
    h = QuadraticFinalCost(torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=F64), torch.tensor([1.0, 3.0], dtype=F64))
    assert torch.allclose(h(x), torch.stack([0.5 * ((x - 1) ** 2).sum(-1), 1.5 * (x**2).sum(-1)]))
    lw = torch.log(torch.tensor([0.25, 0.75], dtype=F64))
    composed = ComposedFinalCost(h, lw, lam=2.0)
    assert composed(x).shape == (1, 2)
    assert torch.allclose(composed(x)[0], -2.0 * torch.log((lw.exp().unsqueeze(-1) * torch.exp(-h(x) / 2.0)).sum(0)))
    assert torch.allclose(composed(x)[0], compose_final_cost(h(x), lw, 2.0))
