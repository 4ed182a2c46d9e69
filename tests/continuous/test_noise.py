"""The model noise: R = λ(σσᵀ)⁻¹ in closed form, and a given R checked against it."""

import pytest
import torch

from torch_lsoc.continuous import ControlNoise

from .oracles import F64


def test_per_channel_sigma_gives_the_diagonal_lsoc_weight():
    noise = ControlNoise(torch.tensor([0.5, 2.0], dtype=F64), lam=3.0)
    torch.testing.assert_close(noise.covariance, torch.diag(torch.tensor([0.25, 4.0], dtype=F64)), rtol=1e-15, atol=0)
    torch.testing.assert_close(noise.control_weight, torch.diag(torch.tensor([12.0, 0.75], dtype=F64)), rtol=1e-15, atol=0)


def test_a_full_sigma_and_a_matching_weight_are_accepted_and_a_wrong_one_refused():
    sigma = torch.tensor([[1.0, 0.0], [0.5, 2.0]], dtype=F64)
    R = 0.7 * torch.linalg.inv(sigma @ sigma.T)
    torch.testing.assert_close(ControlNoise(sigma, 0.7, R).control_weight, R, rtol=1e-14, atol=0)
    with pytest.raises(ValueError, match=r"LSOC condition λR⁻¹ = σσᵀ violated: R σσᵀ / λ differs from the identity by 1 "):
        ControlNoise(sigma, 0.7, 2 * R)
