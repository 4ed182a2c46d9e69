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


def test_later_in_place_changes_of_the_callers_sigma_and_weight_leave_the_noise_as_built():
    sigma = torch.tensor([[1.0, 0.0], [0.3, 1.0]], dtype=F64)
    R = 0.7 * torch.linalg.inv(sigma @ sigma.T)
    noise, expected = ControlNoise(sigma, 0.7, R), sigma.clone()
    sigma.mul_(2.0), R.mul_(3.0)
    assert torch.equal(noise.sigma, expected)
    # The LSOC condition still holds, to rounding, between the σ the rollouts use and the R of the Girsanov term.
    torch.testing.assert_close(noise.control_weight @ noise.sigma @ noise.sigma.T / noise.lam, torch.eye(2, dtype=F64), rtol=0, atol=1e-14)
