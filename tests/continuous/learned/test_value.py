"""Learned values: the final condition holds exactly, gradients are right, inputs are checked."""

import math

import pytest
import torch

from torch_lsoc.continuous import DistanceFinalCost, QuadraticFinalCost, TargetDistanceFinalCost
from torch_lsoc.continuous.learned import ConditionedValueNetwork, ValueNetwork

F64 = torch.float64
GOALS = torch.tensor([[1.0, -0.5, 0.0], [-1.0, 1.0, 2.0]], dtype=F64)


def network(dtype=F64, **kw):
    torch.manual_seed(0)
    net = ValueNetwork(QuadraticFinalCost(GOALS.to(dtype), 1.5), lam=0.5, t_final=2.0, width=16, dtype=dtype, **kw)
    with torch.no_grad():  # a non-trivial normalisation and head, as training would give
        torch.nn.init.normal_(net.mlp.head.weight)
        net.fit_normalisation(torch.randn(100, 3, dtype=dtype) * 2 + 1, torch.randn(100, dtype=dtype) * 3, torch.zeros(100, dtype=dtype))
    return net


def test_final_condition_is_built_in():
    net = network()
    x = torch.randn(5, 4, 3, dtype=F64)
    torch.testing.assert_close(net.value(x, 2.0), net.final_cost(x), rtol=0, atol=0)
    assert not torch.allclose(net.value(x, 1.0), net.final_cost(x))


def test_value_gradient_and_log_z_agree_with_autograd():
    net = network()
    x = torch.randn(6, 3, dtype=F64, requires_grad=True)
    t = torch.rand(6, dtype=F64) * 2
    value, grad = net.value_and_grad(x, t)
    assert value.shape == (2, 6) and grad.shape == (2, 6, 3)
    expected = torch.stack([torch.autograd.grad(net.value(x, t)[f].sum(), x)[0] for f in range(2)])
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(net.log_z(x, t), -value / 0.5, rtol=1e-14, atol=0)


def test_dtype_follows_torch_default_and_float64_on_request():
    assert network(dtype=None if torch.get_default_dtype() == torch.float32 else torch.float32).dtype == torch.float32
    assert network().dtype == F64


def test_fitted_normalisation_leaves_constant_coordinates_at_unit_scale():
    net = network()
    states = torch.randn(50, 3, dtype=F64)
    states[:, 1] = 4.0
    net.fit_normalisation(states, torch.zeros(50, dtype=F64), torch.zeros(50, dtype=F64))
    assert net.x_scale[1] == 1.0 and net.x_mean[1] == 4.0 and net.value_scale == 1.0


def test_bad_input_is_refused():
    net = network()
    with pytest.raises(ValueError, match=r"t must be in \[0, t_f\] = \[0, 2\]"):
        net.value(torch.zeros(3, dtype=F64), 2.5)
    with pytest.raises(ValueError, match=r"t must be in \[0, t_f\]"):
        net.value(torch.zeros(3, dtype=F64), torch.tensor([-0.1, 1.0], dtype=F64))
    with pytest.raises(ValueError, match=r"x must have shape \(\*B, nx\) with nx = 3"):
        net.value(torch.zeros(2, dtype=F64), 1.0)
    with pytest.raises(TypeError, match="x is torch.float32 .* the network is torch.float64"):
        net.value(torch.zeros(3), 1.0)
    with pytest.raises(ValueError, match="activation must be one of"):
        network(activation="relu")


def test_conditioned_network_at_fixed_tasks_is_an_f_task_value():
    torch.manual_seed(0)
    family = TargetDistanceFinalCost(2, scale=80.0, dtype=F64)
    net = ConditionedValueNetwork(family, lam=0.0125, t_final=20.0, width=16, dtype=F64)
    torch.nn.init.normal_(net.mlp.head.weight)
    targets = torch.tensor([[35.0, 28.0] * 2, [35.0, 14.0] * 2], dtype=F64)
    fixed = net.tasks(targets)
    x = torch.randn(5, 8, dtype=F64) * 5 + 20
    value, grad = fixed.value_and_grad(x, 3.0)
    assert value.shape == (2, 5) and grad.shape == (2, 5, 8)
    for f in range(2):
        v_f, g_f = net.value_and_grad(x, 3.0, targets[f].expand(5, 4))
        torch.testing.assert_close(value[f], v_f[0], rtol=1e-14, atol=1e-12)
        torch.testing.assert_close(grad[f], g_f[0], rtol=1e-14, atol=1e-12)
    # The built-in final condition is the family's final cost at those tasks.
    torch.testing.assert_close(fixed.log_z(x, 20.0), -family.tasks(targets)(x) / 0.0125, rtol=1e-14, atol=0)
    # Its tasks are its own: a later in-place change of the caller's tensor does not reach them.
    before = fixed.log_z(x, 3.0)
    targets.add_(5.0)
    torch.testing.assert_close(fixed.log_z(x, 3.0), before, rtol=0, atol=0)
    targets.sub_(5.0)
    with pytest.raises(ValueError, match=r"params must be \(\*B, p\) with p = 4"):
        net.tasks(targets[:, :2])
    # As value_and_grad does: float32 targets would be rounded before a float64 network used them.
    with pytest.raises(ValueError, match=r"params must be .* torch.float64 on cpu; got \(2, 4\) torch.float32"):
        net.tasks(targets.float())


def test_target_family_matches_the_fixed_task_final_cost():
    family = TargetDistanceFinalCost(3, scale=60.0, offset=1.0, bonus=5.0, dtype=F64)
    targets = torch.randn(4, 6, dtype=F64) * 10
    x = torch.randn(7, 12, dtype=F64) * 10
    fixed = DistanceFinalCost(targets.unflatten(-1, (3, 2)), 60.0, 1.0, 5.0)
    torch.testing.assert_close(family(x.unsqueeze(0), targets.unsqueeze(1)), fixed(x), rtol=1e-14, atol=1e-12)
    assert not math.isnan(family.tasks(targets)(x).sum().item())


def test_an_untrained_network_is_the_final_cost():
    net = ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=16, dtype=F64)
    x = torch.randn(4, 3, dtype=F64)
    torch.testing.assert_close(net.value(x, 0.3), net.final_cost(x), rtol=0, atol=0)


@pytest.mark.parametrize("quadratic_degree", [None, 3])
@pytest.mark.parametrize("actuated", [None, [False, True, True]])
def test_renormalisation_keeps_the_function(actuated, quadratic_degree):
    torch.manual_seed(2)
    net = ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=16, actuated=actuated, actuated_scale=0.1,
                       quadratic_degree=quadratic_degree, dtype=F64)
    torch.nn.init.normal_(net.mlp.head.weight)
    if net.mlp_unactuated is not None:
        torch.nn.init.normal_(net.mlp_unactuated.head.weight)
    if net.quadratic is not None:
        for p in net.quadratic.parameters():
            torch.nn.init.normal_(p)
    x = torch.randn(9, 3, dtype=F64)
    before = net.value_and_grad(x, 0.7)
    net.renormalise(torch.randn(200, 3, dtype=F64) * torch.tensor([3.0, 0.2, 1.0], dtype=F64) + 5, torch.tensor(7.0, dtype=F64))
    after = net.value_and_grad(x, 0.7)
    assert net.value_scale == 7.0 and abs(net.x_mean[0].item() - 5) < 1
    for a, b in zip(before, after, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def split_network():
    torch.manual_seed(3)
    net = ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=16, actuated=[False, True, True],
                       actuated_scale=0.1, dtype=F64)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return net


def graph_and_step(net, x, t):
    """The value and gradient as training computes them (the two MLPs apart) and as a control step does (summed)."""
    with torch.no_grad():
        apart = net.value_and_grad(x, t)
    with torch.inference_mode():
        summed = net.value_and_grad(x, t)
    return apart, summed


def test_a_control_step_runs_the_split_value_as_one_summed_mlp_with_the_same_function():
    net = split_network()
    x = torch.randn(7, 3, dtype=F64)
    (value, grad), (value_step, grad_step) = graph_and_step(net, x, 0.4)
    assert not torch.equal(grad, net.final_value_and_grad(x)[1])  # the networks add something
    # The same sums in another order: float64 round-off, relative to the sizes involved.
    torch.testing.assert_close(value_step, value, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(grad_step, grad, rtol=1e-13, atol=1e-13)
    with torch.inference_mode():
        torch.testing.assert_close(net.value(x, 0.4), value, rtol=1e-13, atol=1e-13)


def test_the_summed_mlp_follows_an_optimiser_step_a_load_and_a_dtype_change():
    net = split_network()
    x = torch.randn(7, 3, dtype=F64)
    graph_and_step(net, x, 0.4)  # builds the summed layers
    optimiser = torch.optim.SGD(net.parameters(), lr=0.1)
    net.value_and_grad(x, 0.4)[1].pow(2).sum().backward()
    optimiser.step()
    (_, grad), (_, grad_step) = graph_and_step(net, x, 0.4)
    torch.testing.assert_close(grad_step, grad, rtol=1e-13, atol=1e-13)
    state = {k: v + 0.2 if v.is_floating_point() else v for k, v in split_network().state_dict().items()}
    net.load_state_dict(state)
    (_, grad), (_, grad_step) = graph_and_step(net, x, 0.4)
    torch.testing.assert_close(grad_step, grad, rtol=1e-13, atol=1e-13)
    net.float()
    (_, grad), (_, grad_step) = graph_and_step(net, x.float(), 0.4)
    assert grad_step.dtype == torch.float32
    torch.testing.assert_close(grad_step, grad, rtol=1e-5, atol=1e-5)  # float32 round-off


def test_a_conditioned_split_values_control_step_is_its_graph():
    torch.manual_seed(4)
    family = TargetDistanceFinalCost(2, scale=80.0, dtype=F64)
    net = ConditionedValueNetwork(family, lam=0.0125, t_final=20.0, width=16, actuated=[False, False, True, True] * 2,
                                  actuated_scale=0.01, dtype=F64)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    fixed = net.tasks(torch.tensor([[35.0, 28.0] * 2, [35.0, 14.0] * 2], dtype=F64))
    x = torch.randn(5, 8, dtype=F64) * 5 + 20
    with torch.no_grad():
        value, grad = fixed.value_and_grad(x, 3.0)
    with torch.inference_mode():
        value_step, grad_step = fixed.value_and_grad(x, 3.0)
    torch.testing.assert_close(value_step, value, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(grad_step, grad, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("activation", ["silu", "tanh", "softplus"])
@pytest.mark.parametrize("final_blend", [None, 0.5])
@pytest.mark.parametrize(("actuated", "quadratic_degree"), [(None, None), ([False, True, True], None), (None, 3), ([False, True, True], 3)])
def test_a_control_step_is_the_value_and_its_autograd_gradient(activation, final_blend, actuated, quadratic_degree):
    """A control step folds the normalisation, the time input and the value scale into the layers; it
    must give the training graph's value and the autograd gradient of that value, for every form."""
    torch.manual_seed(5)
    net = ValueNetwork(QuadraticFinalCost(GOALS, 1.5), lam=0.5, t_final=2.0, width=16, activation=activation, final_blend=final_blend,
                       actuated=actuated, actuated_scale=0.1, quadratic_degree=quadratic_degree, dtype=F64)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
        net.fit_normalisation(torch.randn(100, 3, dtype=F64) * 2 + 1, torch.randn(100, dtype=F64) * 3, torch.zeros(100, dtype=F64))
    x = torch.randn(4, 2, 3, dtype=F64)
    for t in (0.0, 0.7, 2.0):
        xg = x.clone().requires_grad_(True)
        value = net.value(xg, t)
        grad = torch.stack([torch.autograd.grad(value[f].sum(), xg, retain_graph=True)[0] for f in range(2)])
        with torch.inference_mode():
            value_step, grad_step = net.value_and_grad(x, t)
        # The same function in another order of sums: float64 round-off relative to the sizes involved.
        torch.testing.assert_close(value_step, value.detach(), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(grad_step, grad, rtol=1e-12, atol=1e-12)
    # A new normalisation (buffers changed in place) is followed, not served from the step's cache.
    net.fit_normalisation(torch.randn(100, 3, dtype=F64) - 3, torch.randn(100, dtype=F64) * 9, torch.zeros(100, dtype=F64))
    (value, grad), (value_step, grad_step) = graph_and_step(net, x, 0.7)
    torch.testing.assert_close(value_step, value, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad_step, grad, rtol=1e-12, atol=1e-12)
