"""Final costs: Theorem 2's composite in closed form, and the hand-written gradients against autograd."""

import math

import pytest
import torch

from torch_lsoc.continuous import ComposedFinalCost, DistanceFinalCost, QuadraticFinalCost, TargetDistanceFinalCost

from .oracles import F64


def test_the_composite_final_cost_is_minus_lambda_log_of_the_weighted_desirabilities():
    targets = torch.tensor([[[0.0, 0.0]], [[3.0, 4.0]]], dtype=F64)  # F = 2 tasks, one member
    h = DistanceFinalCost(targets, scale=2.0)  # h^f = ‖p − p^f‖
    composite = ComposedFinalCost(h, torch.tensor([0.25, 0.75], dtype=F64).log(), lam=0.5)
    x = torch.tensor([[0.0, 0.0, 1.0, 0.2]], dtype=F64)  # at target 1: h = (0, 5)
    expected = -0.5 * math.log(0.25 * math.exp(0.0) + 0.75 * math.exp(-5.0 / 0.5))
    assert composite(x).shape == (1, 1)
    torch.testing.assert_close(composite(x), torch.tensor([[expected]], dtype=F64), rtol=1e-15, atol=0)


def test_the_distance_cost_gradient_is_autograds_away_from_the_targets():
    g = torch.Generator().manual_seed(0)
    targets = torch.randn(3, 2, 2, generator=g, dtype=F64)  # F = 3, two members
    h = DistanceFinalCost(targets, scale=torch.tensor([1.0, 2.0, 0.5], dtype=F64), offset=0.3, bonus=1.0)
    x = torch.randn(5, 8, generator=g, dtype=F64, requires_grad=True)
    value, grad = h.value_and_grad(x.detach())
    torch.testing.assert_close(value, h(x).detach(), rtol=1e-15, atol=0)
    for f in range(3):
        (auto,) = torch.autograd.grad(h(x)[f].sum(), x)
        torch.testing.assert_close(grad[f], auto, rtol=1e-13, atol=1e-14)


def test_the_quadratic_cost_gradient_is_autograds_for_a_non_symmetric_matrix():
    g = torch.Generator().manual_seed(1)
    h = QuadraticFinalCost(torch.randn(2, 3, generator=g, dtype=F64), matrix=torch.randn(2, 3, 3, generator=g, dtype=F64))
    x = torch.randn(4, 5, 3, generator=g, dtype=F64, requires_grad=True)
    value, grad = h.value_and_grad(x.detach())
    torch.testing.assert_close(value, h(x).detach(), rtol=1e-14, atol=1e-15)
    d = x.detach().unsqueeze(0) - h.targets[:, None, None]  # an independent form: ½ Σ_ij d_i Q_ij d_j per point
    torch.testing.assert_close(value, 0.5 * torch.einsum("fabi,fij,fabj->fab", d, h.weight, d), rtol=1e-13, atol=1e-14)
    for f in range(2):
        (auto,) = torch.autograd.grad(h(x)[f].sum(), x)
        torch.testing.assert_close(grad[f], auto, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("position_dims", [(3, 4), (1, 1), (0, 2), (-1, 0)])
def test_distance_final_costs_refuse_position_dims_that_are_not_two_adjacent_member_indices(position_dims):
    with pytest.raises(ValueError, match=r"position_dims must be two adjacent state indices below 4"):
        DistanceFinalCost(torch.zeros(1, 1, 2, dtype=F64), scale=2.0, position_dims=position_dims)
    with pytest.raises(ValueError, match=r"position_dims must be two adjacent state indices below 4"):
        TargetDistanceFinalCost(1, scale=2.0, position_dims=position_dims)
