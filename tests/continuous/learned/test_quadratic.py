"""The learned quadratic form beside the MLPs: the function its coefficients say, through every path
of the network (training graph, control step, Hessian products, renormalisation, checkpoints), and it
learns a linear-quadratic value."""

import math

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticFinalCost, TargetDistanceFinalCost
from torch_lsoc.continuous.learned import (
    ConditionedValueNetwork,
    GaussianStarts,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    load_value_network,
    read_checkpoint,
    save_checkpoint,
)
from torch_lsoc.continuous.learned._quadratic import chebyshev_basis

from .test_training import control_error

F64 = torch.float64
GOALS = torch.tensor([[1.0, -0.5, 0.0], [-1.0, 1.0, 2.0]], dtype=F64)


def randomised(net, seed=0):
    """Every parameter and the normalisation away from their initial values, as training would leave them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.4 * torch.randn(p.shape, generator=g, dtype=p.dtype))
        net.x_mean.copy_(torch.randn(net.nx, generator=g, dtype=F64))
        net.x_scale.copy_(0.5 + torch.rand(net.nx, generator=g, dtype=F64))
        net.value_scale.fill_(1.7)
    return net


def test_the_time_basis_is_chebyshevs():
    t = torch.linspace(-1, 1, 41, dtype=F64)
    expected = torch.stack([torch.cos(k * torch.arccos(t)) for k in range(6)], -1)
    torch.testing.assert_close(chebyshev_basis(t, 6), expected, rtol=0, atol=1e-13)
    assert chebyshev_basis(t, 1).shape == (41, 1)


@pytest.mark.parametrize("final_blend", [None, 0.5])
def test_the_value_is_the_form_its_coefficients_say(final_blend):
    """With the MLP's head at zero, ``V = w h + share · s · Σ_k T_k(t̂)(½ x̂ᵀS_k x̂ + l_kᵀx̂ + m_k)``, the stored
    stored matrices symmetrised and scaled by ``1/(2√d)``: written out here term by term."""
    net = randomised(ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=8, dtype=F64, final_blend=final_blend,
                                  quadratic_degree=2))
    with torch.no_grad():
        net.mlp.head.weight.zero_()
        net.mlp.head.bias.zero_()
    x, t = torch.randn(6, 3, dtype=F64), torch.rand(6, dtype=F64) * 2
    x_hat, t_hat, tau = (x - net.x_mean) / net.x_scale, t - 1.0, 2.0 - t
    M, lin, m = net.quadratic.matrix.detach(), net.quadratic.linear.detach(), net.quadratic.constant.detach()
    expected = []
    for f in range(2):
        q = torch.zeros(6, dtype=F64)
        for k, T_k in enumerate((torch.ones_like(t_hat), t_hat, 2 * t_hat**2 - 1)):
            S = (M[f, k] + M[f, k].T) / (2 * math.sqrt(3))
            q += T_k * (0.5 * ((x_hat @ S) * x_hat).sum(-1) + x_hat @ lin[f, k] + m[f, k])
        h = 0.75 * (x - GOALS[f]).pow(2).sum(-1)
        w, share = (1.0, tau / 2) if final_blend is None else (torch.exp(-tau / 0.5), 1 - torch.exp(-tau / 0.5))
        expected.append(w * h + share * 1.7 * q)
    torch.testing.assert_close(net.value(x, t), torch.stack(expected), rtol=1e-13, atol=1e-13)


def conditioned(quadratic_degree=3):
    family = TargetDistanceFinalCost(1, 2.0, nx_member=2, dtype=F64)
    return randomised(ConditionedValueNetwork(family, lam=0.5, t_final=2.0, width=8, dtype=F64, quadratic_degree=quadratic_degree), seed=3)


def test_a_conditioned_forms_gradient_and_renormalisation():
    """The form reads the task's parameters too (``|x − c|²`` is quadratic in both); its state gradient is
    autograd's, and a renormalisation of the state inputs keeps the function."""
    net = conditioned()
    assert net.quadratic.d == net.nx + net.n_params
    x = torch.randn(7, 2, dtype=F64, requires_grad=True)
    t, params = torch.rand(7, dtype=F64) * 2, torch.randn(7, 2, dtype=F64) + 3
    value, grad = net.value_and_grad(x, t, params)
    (expected,) = torch.autograd.grad(value.sum(), x)
    torch.testing.assert_close(grad[0], expected, rtol=1e-12, atol=1e-12)
    before = net.value_and_grad(x.detach(), t, params)
    net.renormalise(torch.randn(300, 2, dtype=F64) * 4 - 2, torch.tensor(0.3, dtype=F64))
    for a, b in zip(before, net.value_and_grad(x.detach(), t, params), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_a_checkpoint_keeps_the_form_and_one_from_before_it_loads_without(tmp_path):
    dynamics, noise = LinearSDE.brownian(3, dtype=F64), ControlNoise(torch.full((3,), 0.5, dtype=F64), 0.5)
    final = QuadraticFinalCost(GOALS, 1.5)
    net = randomised(ValueNetwork(final, lam=0.5, t_final=2.0, width=8, dtype=F64, quadratic_degree=2))
    path = save_checkpoint(tmp_path / "q.pt", net, dynamics=dynamics, noise=noise, running_cost=None)
    loaded = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None)
    x = torch.randn(5, 3, dtype=F64)
    assert loaded.quadratic is not None and torch.equal(loaded.value(x, 0.4), net.value(x, 0.4))
    plain = randomised(ValueNetwork(final, lam=0.5, t_final=2.0, width=8, dtype=F64))
    save_checkpoint(path, plain, dynamics=dynamics, noise=noise, running_cost=None)
    payload = read_checkpoint(path)
    del payload["architecture"]["quadratic_degree"]  # what a checkpoint written before the setting holds
    torch.save(payload, path)
    old = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None)
    assert old.quadratic is None and torch.equal(old.value(x, 0.4), plain.value(x, 0.4))


@pytest.mark.parametrize("degree", [-1, 1.5, True, "2"])
def test_a_bad_degree_is_refused(degree):
    with pytest.raises(ValueError, match="quadratic_degree must be an integer >= 0"):
        ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=8, quadratic_degree=degree)


def test_the_form_learns_a_brownian_value_the_small_mlp_alone_does_not():
    """4-D Brownian motion with a quadratic final cost, a 2 × 4 MLP (too small for ``‖x‖²/(1 + τ)`` in four
    inputs) with and without the form, the same 300 steps at Adam 3e-2: the form reaches a control error the
    MLP alone does not (measured 5.6 % against 34 %; the bounds leave room for other machines' round-off)."""
    errors = {}
    for degree in (None, 3):
        torch.manual_seed(0)
        n = 4
        dynamics, noise = LinearSDE.brownian(n, dtype=F64), ControlNoise(torch.ones(n, dtype=F64), 1.0)
        net = ValueNetwork(QuadraticFinalCost(torch.zeros(1, n, dtype=F64), 1.0), lam=1.0, t_final=1.0, width=4, dtype=F64,
                           quadratic_degree=degree)
        starts = GaussianStarts(torch.zeros(n, dtype=F64), torch.ones(n, dtype=F64), latest=0.9)
        config = TrainingConfig(steps=300, paths=64, dt=0.05, lr=3e-2, lr_final=1e-4, clip=100.0)
        ValueTrainer(net, dynamics, noise, None, starts, config).train()
        errors[degree] = control_error(net, dynamics, noise, n=n)
    assert errors[3] < 0.08
    assert errors[None] > 3 * errors[3]
