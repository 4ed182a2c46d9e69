"""Each point's own task only (``heads``): the same numbers as all tasks' picked at that task."""

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticFinalCost, TargetDistanceFinalCost
from torch_lsoc.continuous.learned import ConditionedValueNetwork, ValueNetwork
from torch_lsoc.continuous.learned._losses import path_loss, step_terms
from torch_lsoc.continuous.learned._paths import own_paths

from ..oracles import brownian_training_paths, own_task

F64 = torch.float64
GOALS = torch.tensor([[1.0, -0.5, 0.0], [-1.0, 1.0, 2.0], [0.5, 0.5, -1.0]], dtype=F64)
FORMS = [(None, None, None), ([False, True, True], None, None), (None, 3, None), ([False, True, True], 3, 0.5)]


def trained_like(actuated, quadratic_degree, final_blend, goals=GOALS):
    torch.manual_seed(7)
    net = ValueNetwork(QuadraticFinalCost(goals, 1.5), lam=0.5, t_final=2.0, width=16, actuated=actuated, actuated_scale=0.1,
                       final_blend=final_blend, quadratic_degree=quadratic_degree, dtype=F64)
    with torch.no_grad():  # every weight (heads and form included) away from its zero start
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
        net.fit_normalisation(torch.randn(100, 3, dtype=F64) * 2 + 1, torch.randn(100, dtype=F64) * 3, torch.zeros(100, dtype=F64))
    return net


@pytest.mark.parametrize(("actuated", "quadratic_degree", "final_blend"), FORMS)
def test_own_task_values_and_gradients_are_all_tasks_picked_in_every_mode(actuated, quadratic_degree, final_blend):
    net = trained_like(actuated, quadratic_degree, final_blend)
    x, heads = torch.randn(5, 6, 3, dtype=F64), torch.tensor([2, 0, 1, 1, 0, 2])
    t = torch.linspace(0.0, 2.0, 5, dtype=F64).unsqueeze(-1)
    # The training graph: values, gradients and the parameters' gradient of a loss built on both.
    all_v, all_g = own_task(*net.value_and_grad_unchecked(x, t), heads)
    own_v, own_g = net.value_and_grad_unchecked(x, t, heads=heads)
    assert own_v.shape == (1, 5, 6) and own_g.shape == (1, 5, 6, 3)
    # The same sums in another order: float64 round-off relative to the sizes involved.
    torch.testing.assert_close(own_v, all_v, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(own_g, all_g, rtol=1e-13, atol=1e-13)
    expected = torch.autograd.grad((all_v.pow(2).sum() + all_g.pow(3).sum()), list(net.parameters()))
    got = torch.autograd.grad((own_v.pow(2).sum() + own_g.pow(3).sum()), list(net.parameters()))
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    # Outside grad mode (a rollout), and without the gradient.
    with torch.no_grad():
        torch.testing.assert_close(net.value_and_grad_unchecked(x, t, heads=heads)[1], all_g, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(net.value_and_grad_unchecked(x, t, grad=False, heads=heads)[0], all_v, rtol=1e-13, atol=1e-13)
    # A control step (inference mode, one time): the folded layers with each point's own head.
    with torch.no_grad():
        all_step = own_task(*net.value_and_grad_unchecked(x[0], torch.tensor(0.7, dtype=F64)), heads)
    with torch.inference_mode():
        own_step = net.value_and_grad_unchecked(x[0], torch.tensor(0.7, dtype=F64), heads=heads)
    assert own_step[1].shape == (1, 6, 3)
    for a, b in zip(own_step, all_step, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_one_task_has_nothing_to_choose():
    net = trained_like(None, 2, None, goals=GOALS[:1])
    x, heads = torch.randn(4, 3, dtype=F64), torch.zeros(4, dtype=torch.long)
    t = torch.full((4,), 0.3, dtype=F64)
    for a, b in zip(net.value_and_grad_unchecked(x, t, heads=heads), net.value_and_grad_unchecked(x, t), strict=True):
        assert torch.equal(a, b)
    family = TargetDistanceFinalCost(1, scale=5.0, dtype=F64)
    conditioned = ConditionedValueNetwork(family, lam=0.5, t_final=2.0, width=8, dtype=F64)
    x4, params = torch.randn(4, 4, dtype=F64), torch.randn(4, 2, dtype=F64)
    for a, b in zip(conditioned.value_and_grad_unchecked(x4, t, params, heads=heads), conditioned.value_and_grad_unchecked(x4, t, params),
                    strict=True):  # fmt: skip
        assert torch.equal(a, b)


@pytest.mark.parametrize("kind", ["path", "log_variance", "one_step"])
@pytest.mark.parametrize(("quadrature", "ito_correction"), [("left", False), ("trapezoid", False), ("left", True)])
def test_own_task_loss_is_the_loss_on_each_paths_own_task(kind, quadrature, ito_correction):
    """``step_terms(own_only=True)`` against the full terms under the own-paths mask: the same loss,
    per-task parts and parameter gradient (the Itô correction's probes from the same generator)."""
    net = trained_like([False, True, True], 2, None)
    paths = brownian_training_paths(GOALS, torch.tensor([1.0, 2.0, 0.5], dtype=F64), 0.7, 0.5, 2.0, 0.25, 12)
    dynamics, noise = LinearSDE.brownian(3, dtype=F64), ControlNoise(torch.full((3,), 0.7, dtype=F64), 0.5)
    mask = paths.active.unsqueeze(0) & own_paths(paths.follows, 3).unsqueeze(1)
    results = []
    for own_only in (False, True):
        terms = step_terms(net, dynamics, noise, None, paths, quadrature, ito_correction, torch.Generator().manual_seed(3), own_only=own_only)
        loss, per_task = path_loss(kind, *terms, mask, net.value_scale)
        results.append((loss, per_task, torch.autograd.grad(loss, list(net.parameters()))))
        if own_only:
            assert terms[0].shape[0] == 1 and terms[2].shape == (1, 12)
    (loss, per_task, grads), (own_loss, own_per_task, own_grads) = results
    assert loss > 0
    torch.testing.assert_close(own_loss, loss, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(own_per_task, per_task, rtol=1e-12, atol=0.0)
    for a, b in zip(own_grads, grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
