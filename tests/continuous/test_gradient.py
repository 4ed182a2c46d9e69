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



def test_the_batched_per_task_gradient_passes_gradcheck_and_matches_central_differences():
    # A non-quadratic, cross-coupled log_z of F = 3 tasks, so that a task's gradient taken from the
    # wrong copy, or summed over tasks, would show.
    g = torch.Generator().manual_seed(0)
    A = torch.randn(3, 3, 3, generator=g, dtype=F64)
    c = torch.randn(3, 3, generator=g, dtype=F64)

    def log_z(x, t):  # (*B, 3) -> (F, *B)
        quad = torch.einsum("...i,fij,...j->f...", x, A, x)
        return -0.5 * quad + torch.sin(x @ c.T).movedim(-1, 0) * (1.0 + t)

    x = torch.randn(4, 3, generator=g, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: log_z(y, 0.25), (x,))  # autograd itself, in float64
    dynamics = LinearSDE(torch.zeros(3, 3, dtype=F64), torch.eye(3, dtype=F64))
    model = GradientDesirability(log_z, dynamics, ControlNoise(torch.ones(3, dtype=F64), 1.0), 3)
    control = model.estimate(x.detach(), 0.25).control  # σσᵀBᵀ∇log Z = ∇log Z here, (F, B, 3)
    h = 1e-5  # central differences: truncation O(h²)·|log_z'''| ≈ 1e-10, rounding ≈ 1e-16/h ≈ 1e-11
    for i in range(3):
        step = torch.zeros(3, dtype=F64)
        step[i] = h
        numeric = (log_z(x.detach() + step, 0.25) - log_z(x.detach() - step, 0.25)) / (2 * h)
        torch.testing.assert_close(control[..., i], numeric, rtol=0, atol=1e-8)
