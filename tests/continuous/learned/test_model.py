"""A learned value in the desirability-model slot: analytic controls, autograd controls, Theorem 2."""

import pytest
import torch

from torch_lsoc.continuous import (
    BlendedPolicy,
    ComposedPolicy,
    ControlNoise,
    DistanceFinalCost,
    GradientDesirability,
    TeamDynamics,
)
from torch_lsoc.continuous.learned import LearnedDesirability, ValueNetwork, composite_log_z
from torch_lsoc.models import Unicycle

F64 = torch.float64


def team_value():
    """Two unicycles (nx 8, nu 4): B(x) is not the identity and the noise is not isotropic."""
    torch.manual_seed(0)
    targets = torch.tensor([[[3.0, 2.0], [1.0, 4.0]], [[0.0, -2.0], [2.0, 2.0]]], dtype=F64)
    net = ValueNetwork(DistanceFinalCost(targets, scale=4.0), lam=0.3, t_final=5.0, width=16, dtype=F64)
    torch.nn.init.normal_(net.mlp.head.weight)  # a non-trivial head, as training would give
    dynamics = TeamDynamics.replicate(Unicycle(), 2)
    noise = ControlNoise(torch.tensor([0.5, 0.2, 0.5, 0.2], dtype=F64), 0.3)
    return net, dynamics, noise


def test_analytic_controls_equal_autograd_controls():
    net, dynamics, noise = team_value()
    x = torch.randn(6, 8, dtype=F64) + 1
    learned = LearnedDesirability(net, dynamics, noise).estimate(x, 1.5)
    autograd = GradientDesirability(net.log_z, dynamics, noise, 2).estimate(x, 1.5)
    assert learned.control.shape == (2, 6, 4)
    torch.testing.assert_close(learned.log_z, autograd.log_z, rtol=1e-14, atol=0)
    torch.testing.assert_close(learned.control, autograd.control, rtol=1e-10, atol=1e-12)


def test_theorem2_on_learned_heads_by_autograd_equals_the_mixture_of_controls():
    net, dynamics, noise = team_value()
    x = torch.randn(6, 8, dtype=F64) + 1
    log_w = torch.log(torch.tensor([0.3, 0.7], dtype=F64))
    mixed = ComposedPolicy(LearnedDesirability(net, dynamics, noise), log_w).act(x, 2.0)
    composite = GradientDesirability(composite_log_z(net, log_w), dynamics, noise, 1).estimate(x, 2.0)
    torch.testing.assert_close(composite.control[0], mixed.control, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(composite.log_z[0], mixed.log_z, rtol=1e-14, atol=0)


def test_mismatched_parts_are_refused():
    net, dynamics, noise = team_value()
    with pytest.raises(ValueError, match="noise.lam = 1.0 differs from the learned value's lam = 0.3"):
        LearnedDesirability(net, dynamics, ControlNoise(torch.ones(4, dtype=F64), 1.0))
    with pytest.raises(ValueError, match="dimensions differ"):
        LearnedDesirability(net, TeamDynamics.replicate(Unicycle(), 3), ControlNoise(torch.ones(6, dtype=F64), 0.3))
    with pytest.raises(ValueError, match=r"log_weights must have shape \(2,\)"):
        composite_log_z(net, torch.zeros(3, dtype=F64))


def test_kernel_blend_mixes_the_feedback_controls_with_constant_weights():
    net, dynamics, noise = team_value()
    model = LearnedDesirability(net, dynamics, noise)
    x = torch.randn(6, 8, dtype=F64) + 1
    log_w = torch.log(torch.tensor([0.3, 0.7], dtype=F64))
    step = BlendedPolicy(model, log_w).act(x, 2.0)
    controls = model.estimate(x, 2.0).control
    torch.testing.assert_close(step.control, 0.3 * controls[0] + 0.7 * controls[1], rtol=1e-14, atol=1e-14)
    assert not torch.allclose(step.control, ComposedPolicy(model, log_w).act(x, 2.0).control)


@pytest.mark.parametrize(("log_w", "message"), [([float("nan"), 0.0], r"finite or -inf .* got nan for task 0"),
                                                ([0.0, float("inf")], r"finite or -inf .* got inf for task 1"),
                                                ([-float("inf"), -float("inf")], "-inf for all 2 tasks")])
def test_composite_log_weights_that_are_no_weights_are_refused(log_w, message):
    net, _, _ = team_value()
    with pytest.raises(ValueError, match=message):
        composite_log_z(net, torch.tensor(log_w, dtype=F64))


def test_a_composite_with_one_task_left_out_is_that_task():
    net, _, _ = team_value()
    x = torch.randn(6, 8, dtype=F64) + 1
    torch.testing.assert_close(composite_log_z(net, torch.tensor([-float("inf"), 0.0], dtype=F64))(x, 2.0)[0], net.log_z(x, 2.0)[1],
                               rtol=0, atol=0)
