"""GradientDesirability: a differentiable log_z (here the closed form) in place of a learned log_z_θ."""

import torch

from torch_lsoc.continuous import ComposedPolicy, ControlNoise, GradientDesirability, LinearSDE

from .oracles import F64, brownian_control, brownian_log_z


def test_gradient_desirability_gives_the_lsoc_control_of_a_closed_form_log_z():
    goals = torch.tensor([[1.0, -0.5], [-1.0, 1.0]], dtype=F64)
    alphas = torch.tensor([2.0, 0.5], dtype=F64)
    sigma, lam, T = 0.8, 1.5, 2.0

    def log_z(x, t):  # (*B, 2) -> (F, *B): the oracle stands in for a trained log_z_θ
        return torch.stack([brownian_log_z(x, goals[f], alphas[f], sigma, lam, T - t) for f in range(2)])

    model = GradientDesirability(log_z, LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.full((2,), sigma, dtype=F64), lam), 2)
    x = torch.tensor([[0.3, 0.2], [2.0, -1.0], [0.0, 0.0]], dtype=F64)
    e = model.estimate(x, 0.5)
    expected = torch.stack([brownian_control(x, goals[f], alphas[f], sigma, lam, T - 0.5) for f in range(2)])
    assert e.control.shape == (2, 3, 2)
    assert torch.allclose(e.control, expected, rtol=1e-12, atol=1e-12)
    step = ComposedPolicy(model, torch.log(torch.tensor([0.5, 0.5], dtype=F64))).act(x, 0.5)
    W = torch.softmax(e.log_z + torch.log(torch.tensor([[0.5], [0.5]], dtype=F64)), 0)
    assert torch.allclose(step.control, (W.unsqueeze(-1) * expected).sum(0), rtol=1e-12)

