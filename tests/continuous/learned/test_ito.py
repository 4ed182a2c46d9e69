"""The Itô-remainder correction of the path losses: exact on a quadratic value, mean zero for any
value, and the network's Hessian products against double reverse-mode autograd."""

import math

import pytest
import torch

import torch_lsoc.continuous.learned._losses as losses
from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticFinalCost
from torch_lsoc.continuous.learned import (
    GaussianStarts,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    path_loss,
    step_terms,
)
from torch_lsoc.continuous.learned._losses import hessian_vector_products, ito_remainders

from ..oracles import F64, AnalyticBrownianValue, brownian_training_paths

SIGMA, LAM, T = 0.8, 1.0, 1.0
GOALS = torch.tensor([[1.0, -0.5, 0.2], [-1.0, 1.0, 0.0]], dtype=F64)
ALPHAS = torch.tensor([1.0, 1.5], dtype=F64)
DYNAMICS = LinearSDE.brownian(3, dtype=F64)
NOISE = ControlNoise(torch.full((3,), SIGMA, dtype=F64), LAM)


def paths(dt, n_paths=2000, seed=0):
    return brownian_training_paths(GOALS, ALPHAS, SIGMA, LAM, T, dt, n_paths, seed)


@pytest.fixture(params=["exact", "probe"])
def branch(request, monkeypatch):
    """Both ways of forming the remainder: one product per channel, or two with a Rademacher probe."""
    monkeypatch.setattr(losses, "ITO_EXACT_CHANNELS", 3 if request.param == "exact" else 0)
    return request.param


def test_the_remainder_of_a_quadratic_value_is_exact(branch):
    """∇²V = (λα/s) I and σσᵀ = σ²I: the remainder is ½ dt σ² (λα/s)(‖z‖² − n), and the probe's
    trace estimate is exact on a diagonal form."""
    dt, batch = 0.05, paths(0.05, n_paths=300)
    truth = AnalyticBrownianValue(GOALS, ALPHAS, SIGMA, LAM, T)
    got = ito_remainders(truth, DYNAMICS, NOISE, batch.states[:-1], batch.times[:-1].unsqueeze(-1), None, batch.noise, dt,
                         torch.Generator().manual_seed(1))
    s = LAM + ALPHAS.reshape(-1, 1, 1) * SIGMA**2 * (T - batch.times[:-1]).reshape(1, -1, 1)
    expected = 0.5 * dt * SIGMA**2 * LAM * ALPHAS.reshape(-1, 1, 1) / s * (batch.noise.pow(2).sum(-1) - 3)
    assert got.shape == expected.shape == (2, 20, 300)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-14)


def test_the_correction_removes_most_of_the_true_values_path_loss():
    """For the true V the path residual is mostly the Itô remainders (its Euler part is exact here:
    no drift); with them subtracted what is left is the O(dt²) time-variation of V over a step."""
    batch = paths(0.05)
    truth = AnalyticBrownianValue(GOALS, ALPHAS, SIGMA, LAM, T)

    def loss(ito):
        return path_loss("path", *step_terms(truth, DYNAMICS, NOISE, None, batch, "trapezoid", ito), batch.active,
                         truth.value_scale)[0].item()

    plain, corrected = loss(False), loss(True)
    assert plain > 1e-3
    assert corrected < 0.05 * plain


def network(seed=0, blend=None, quadratic_degree=None):
    torch.manual_seed(seed)
    final = QuadraticFinalCost(GOALS, ALPHAS)
    net = ValueNetwork(final, lam=LAM, t_final=T, width=16, dtype=F64, final_blend=blend, quadratic_degree=quadratic_degree)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.5)  # a value far from quadratic
    return net


@pytest.mark.parametrize("quadratic_degree", [None, 2])
@pytest.mark.parametrize("blend", [None, 0.3])
def test_network_hessian_products_match_double_backward(blend, quadratic_degree):
    """Forward mode through the network's input gradient and the final cost's closed-form one,
    against reverse mode twice through the value; and an untrained network (``V = w(t)·h``)
    against ``∇²h`` of the final cost's own evaluation."""
    g = torch.Generator().manual_seed(2)
    x, t = torch.randn(5, 3, generator=g, dtype=F64), torch.rand(5, generator=g, dtype=F64)
    d = torch.randn(2, 5, 3, generator=g, dtype=F64)
    untrained = ValueNetwork(QuadraticFinalCost(GOALS, ALPHAS), lam=LAM, t_final=T, width=8, dtype=F64, final_blend=blend)
    for net in (network(blend=blend, quadratic_degree=quadratic_degree), untrained):
        got = hessian_vector_products(net, x, t, None, d)  # (F, D, 5, 3)
        for f in range(2):
            for k in range(5):
                if net is untrained:
                    hessian = net.final_weight(t[k]) * torch.autograd.functional.hessian(lambda y, f=f, net=net: net.final_cost(y)[f], x[k])
                else:
                    hessian = torch.autograd.functional.hessian(lambda y, f=f, k=k, net=net: net.value_and_grad_unchecked(y, t[k])[0][f], x[k])
                for j in range(2):
                    torch.testing.assert_close(got[f, j, k], hessian @ d[j, k], rtol=1e-10, atol=1e-12)


def test_the_correction_needs_a_closed_form_final_gradient():
    class AutogradOnly(QuadraticFinalCost):
        value_and_grad = property(lambda self: (_ for _ in ()).throw(AttributeError))  # hasattr: False

    net = ValueNetwork(AutogradOnly(GOALS, ALPHAS), lam=LAM, t_final=T, width=8, dtype=F64)
    starts = GaussianStarts(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="ito_correction needs a final cost with a closed-form value_and_grad.*AutogradOnly has none"):
        ValueTrainer(net, DYNAMICS, NOISE, None, starts, TrainingConfig(dt=0.1, ito_correction=True))
    ValueTrainer(net, DYNAMICS, NOISE, None, starts, TrainingConfig(dt=0.1))  # without it, fine


def test_the_estimate_has_mean_zero_for_any_value(branch):
    """Given the state, the estimate averages to 0 over the step's noise (and the probe): it leaves
    the losses' minimiser where it was."""
    net = network(1)
    n, dt = 20_000, 0.05
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 1, 3, generator=g, dtype=F64).expand(1, n, 3)
    z = torch.randn(1, n, 3, generator=g, dtype=F64)
    c = ito_remainders(net, DYNAMICS, NOISE, x, torch.full((1, 1), 0.3, dtype=F64), None, z, dt, g)
    mean, error = c.mean(-1), c.std(-1) / math.sqrt(n)
    assert bool((error > 0).all())
    assert bool((mean.abs() < 4 * error).all()), (mean, error)
