"""Receding-horizon controllers: warm start, online composite, composed (model-driven) policy."""

import pytest
import torch

from torch_lsoc._compose import kernel_log_weights
from torch_lsoc._graph import AgentGraph
from torch_lsoc.continuous import (
    BlendedPolicy,
    ComposedPolicy,
    ControlNoise,
    DesirabilityEstimate,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticFinalCost,
    RecedingHorizonController,
    compose_estimate,
    subsystem_controllers,
)

from .oracles import F64, WalledFinalCost
from .team_fixtures import GOAL, STARTS, TARGETS, controllers

X2 = STARTS.flatten()  # subsystem of agent 2 = {1, 2, 3}


def test_warm_start_is_the_executed_plan_shifted_by_one_step():
    controller = controllers(TARGETS[:1], seed=0)[2]
    first = controller.act(X2, 0.0)
    plan = first.components.control_sequence[0]
    assert torch.equal(first.control, plan[0])
    assert torch.equal(controller.plan[:-1], plan[1:]) and torch.all(controller.plan[-1] == 0)
    controller.reset()
    assert controller.plan is None


def test_without_warm_start_every_step_samples_around_zero():
    """Same generator seed: the cold controller's second step equals a fresh controller's first
    step at that state (a zero proposal), and differs from the warm-started one's."""
    cold, warm = controllers(TARGETS[:1], seed=0, warm_start=False)[2], controllers(TARGETS[:1], seed=0)[2]
    cold.act(X2, 0.0), warm.act(X2, 0.0)
    second_cold, second_warm = cold.act(X2, 0.1), warm.act(X2, 0.1)
    fresh = controllers(TARGETS[:1], seed=0)[2]
    fresh.act(X2, 0.0)  # advance the generator exactly as the others did
    fresh.reset()
    zero_proposal = fresh.act(X2, 0.1)
    assert torch.equal(second_cold.control, zero_proposal.control)
    assert not torch.allclose(second_warm.control, zero_proposal.control)


def test_online_composite_is_compose_estimate_of_the_shared_rollouts():
    lw = kernel_log_weights(TARGETS.repeat(1, 3), GOAL.repeat(3), precision=0.05)
    online = controllers(TARGETS, seed=3, log_weights={1: lw, 2: lw, 3: lw})[2]
    step = online.act(X2, 0.0)
    reference = controllers(TARGETS, seed=3)[2].estimator.estimate(X2, 0.0, proposal=torch.zeros(8, 6, dtype=F64))
    composite = compose_estimate(reference, lw)
    assert torch.allclose(step.control, composite.control[0], rtol=1e-12, atol=1e-12)
    assert torch.allclose(step.log_z, composite.log_z[0], rtol=1e-12)
    assert torch.allclose(step.ess, composite.ess[0], rtol=1e-12)
    # Both tasks come from the same rollouts: the components differ only through h^f.
    assert step.components.log_z.shape == (2,)


def test_component_mode_executes_the_chosen_task():
    second = controllers(TARGETS, seed=5, task=1)[2]
    step = second.act(X2, 0.0)
    assert torch.equal(step.control, step.components.control[1])


class ConstantModel:
    """A stand-in for a learned desirability model: fixed log Z and controls for two tasks."""

    n_tasks, nu = 2, 3

    def estimate(self, x, t):
        log_z = torch.tensor([-1.0, -3.0], dtype=x.dtype).reshape(2, *(1,) * (x.ndim - 1)).expand(2, *x.shape[:-1])
        control = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=x.dtype)
        return DesirabilityEstimate(log_z, control.reshape(2, *(1,) * (x.ndim - 1), 3).expand(2, *x.shape[:-1], 3))


def test_composed_policy_mixes_any_desirability_model():
    lw = torch.log(torch.tensor([0.5, 0.5], dtype=F64))
    step = ComposedPolicy(ConstantModel(), lw).act(torch.zeros(4, 5, dtype=F64), 0.0)
    W = torch.softmax(torch.tensor([-1.0, -3.0], dtype=F64), 0)
    assert step.control.shape == (4, 3) and step.ess is None
    assert torch.allclose(step.control[0], torch.tensor([W[0], W[1], 0.0], dtype=F64))
    assert torch.allclose(step.log_z, torch.logsumexp(lw + torch.tensor([-1.0, -3.0], dtype=F64), 0).expand(4))


def test_final_time_shrinks_the_window_to_end_there():
    controller = controllers(TARGETS[:1], seed=0, horizon=8, final_time=1.0)[2]
    assert [controller.window(t) for t in (0.0, 0.2, 0.5, 0.9, 0.96)] == [8, 8, 5, 1, 1]  # 0.4 of a step left: one
    for n, t in enumerate((0.0, 0.1, 0.2, 0.3, 0.4, 0.5)):
        step = controller.act(X2, t)
        assert step.components.control_sequence.shape == (1, min(8, 10 - n), 6)
    # The warm start keeps the executed plan's tail: the shrinking window drops the zero padding.
    assert controller.plan.shape == (5, 6)


@pytest.mark.parametrize("t", [1.0, 1.05, 3.0])
def test_a_step_at_or_past_the_final_time_is_refused_not_planned_past_it(t):
    controller = controllers(TARGETS[:1], seed=0, horizon=8, final_time=1.0)[2]
    with pytest.raises(ValueError, match=f"t = {t} is at or past the task's final_time 1.0"):
        controller.act(X2, t)
    with pytest.raises(ValueError, match="at or past the task's final_time"):
        controller.window(t)


def test_log_weights_of_nan_or_plus_infinity_are_refused_when_the_policy_is_built():
    bad = torch.tensor([0.0, torch.inf], dtype=F64)
    with pytest.raises(ValueError, match="log_weights must be finite or -inf .*, got inf for task 1"):
        controllers(TARGETS, seed=0, log_weights={1: bad, 2: bad, 3: bad})
    with pytest.raises(ValueError, match="log_weights must be finite or -inf .*, got nan for task 0"):
        ComposedPolicy(ConstantModel(), torch.tensor([torch.nan, 0.0], dtype=F64))


def test_an_unreachable_online_composite_gives_a_finite_plan_and_keeps_running():
    est = PathIntegralEstimator(LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64)), WalledFinalCost(),
                                horizon=5, dt=0.01, n_rollouts=100, generator=torch.Generator().manual_seed(0), allow_unreachable=True)
    controller = RecedingHorizonController(est, log_weights=torch.tensor([0.5, 0.5], dtype=F64).log())
    x = torch.tensor([[5.0], [-5.0]], dtype=F64)  # state 0: every rollout of both tasks has infinite cost
    first = controller.act(x, 0.0)
    assert first.ess[0] == 0 and torch.isfinite(first.control).all() and torch.isfinite(controller.plan).all()
    second = controller.act(x, 0.01)  # the warm start from there is a plan like any other
    assert torch.isneginf(second.log_z[0]) and torch.isfinite(second.log_z[1])


@pytest.mark.parametrize("policy", [ComposedPolicy, BlendedPolicy])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_log_weights_given_as_numbers_take_the_dtype_of_the_models_estimates(policy, dtype):
    x = torch.zeros(4, 5, dtype=dtype)
    step = policy(ConstantModel(), [-0.5, -1.0]).act(x, 0.0)
    reference = policy(ConstantModel(), torch.tensor([-0.5, -1.0], dtype=dtype)).act(x, 0.0)
    assert step.control.dtype == dtype and torch.equal(step.control, reference.control) and torch.equal(step.log_z, reference.log_z)


def test_a_noise_sigma_given_as_numbers_takes_the_dtype_of_the_agent_model():
    graph, final = AgentGraph(2, [(1, 2)]), QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), weight=1.0)
    built = subsystem_controllers(graph, LinearSDE.brownian(1, dtype=F64), {}, {1: final, 2: final}, [1.0], horizon=3, dt=0.1,
                                  n_rollouts=8)
    assert all(c.estimator.noise.sigma.dtype == F64 for c in built.values())


def test_a_warm_start_shorter_than_the_window_is_padded_with_zeros():
    generator = torch.Generator().manual_seed(0)
    est = PathIntegralEstimator(LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64)),
                                QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), weight=1.0), horizon=5, dt=0.1, n_rollouts=64,
                                generator=generator)
    controller, x = RecedingHorizonController(est, final_time=1.0), torch.ones(3, 1, dtype=F64)
    controller.act(x, 0.8)  # two steps to the final time: the kept plan has two steps
    short, state = controller.plan.clone(), generator.get_state()
    step = controller.act(x, 0.0)  # e.g. a new episode without reset(): a window of five
    generator.set_state(state)
    expected = est.estimate(x, 0.0, proposal=torch.cat((short, torch.zeros(3, 3, 1, dtype=F64))), horizon=5)
    assert torch.equal(step.control, expected.control[0]) and torch.equal(step.log_z, expected.log_z[0])
