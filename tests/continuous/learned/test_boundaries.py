"""Learned values at their boundaries: parts of another dtype, non-finite inputs, conditioned tasks
in the composite, configurations of numpy numbers, and the team trainer's parts."""

import numpy as np
import pytest
import torch

from torch_lsoc.continuous import (
    ControlNoise,
    DistanceFinalCost,
    LinearSDE,
    QuadraticCost,
    QuadraticFinalCost,
    TargetDistanceFinalCost,
    TeamDynamics,
)
from torch_lsoc.continuous.learned import (
    BoxStarts,
    BoxTasks,
    ConditionedValueNetwork,
    GaussianStarts,
    LearnedDesirability,
    MixedStarts,
    TeamClosedLoopTrainer,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    composite_log_z,
    load_value_network,
    save_checkpoint,
)
from torch_lsoc.models import Unicycle

from .test_team_closed_loop import SIGMA, pair_problem

F64 = torch.float64
GOALS = torch.tensor([[1.0, -0.5, 0.0], [-1.0, 1.0, 2.0]])


def value(dtype=F64):
    torch.manual_seed(0)
    net = ValueNetwork(QuadraticFinalCost(GOALS.to(dtype), 1.5), lam=0.5, t_final=2.0, width=8, dtype=dtype)
    torch.nn.init.normal_(net.mlp.head.weight)
    return net


def conditioned():
    torch.manual_seed(0)
    net = ConditionedValueNetwork(TargetDistanceFinalCost(2, scale=3.0, dtype=F64), lam=0.3, t_final=2.0, width=8, dtype=F64)
    torch.nn.init.normal_(net.mlp.head.weight)
    return net


def test_a_value_in_another_dtype_than_its_dynamics_and_noise_is_refused_naming_both():
    brownian, noise = LinearSDE.brownian(3, dtype=F64), ControlNoise(torch.ones(3, dtype=F64), 0.5)
    with pytest.raises(TypeError, match="dtype mismatch: value is torch.float32 but noise is torch.float64"):
        LearnedDesirability(value(torch.float32), brownian, noise)


def test_fixed_tasks_of_a_conditioned_network_compose_and_control_like_heads():
    net = conditioned()
    params = torch.tensor([[35.0, 28.0] * 2, [35.0, 14.0] * 2], dtype=F64) / 10
    tasks = net.tasks(params)
    assert (tasks.dtype, tasks.device) == (F64, torch.device("cpu"))
    x, log_w = torch.randn(5, 8, dtype=F64) * 2, torch.log(torch.tensor([0.3, 0.7], dtype=F64))
    # The same logsumexp of the same numbers: equal to round-off.
    expected = torch.logsumexp(log_w.unsqueeze(-1) + tasks.log_z(x, 0.5), 0)
    torch.testing.assert_close(composite_log_z(tasks, log_w)(x, 0.5)[0], expected, rtol=1e-14, atol=0)
    dynamics, noise = LinearSDE.brownian(8, dtype=F64), ControlNoise(torch.full((8,), 0.4, dtype=F64), 0.3)
    assert LearnedDesirability(tasks, dynamics, noise).estimate(x, 0.5).control.shape == (2, 5, 8)


def test_non_finite_states_and_task_parameters_are_refused():
    net = value()
    bad = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 1.0, 0.0]], dtype=F64)
    for call in (net.value, net.value_and_grad, net.log_z):
        with pytest.raises(ValueError, match=r"x must be finite, got nan at index \(1, 0\)"):
            call(bad, 0.5)
    model = LearnedDesirability(net, LinearSDE.brownian(3, dtype=F64), ControlNoise(torch.ones(3, dtype=F64), 0.5))
    with pytest.raises(ValueError, match="x must be finite"):
        model.estimate(bad.clone().fill_(float("inf")), 0.5)
    family = conditioned()
    with pytest.raises(ValueError, match="params must be finite"):
        family.value_and_grad(torch.zeros(8, dtype=F64), 0.5, torch.tensor([1.0, float("nan"), 0.0, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="params must be finite"):
        family.tasks(torch.full((2, 4), float("inf"), dtype=F64))


def brownian_trainer(config, checkpoint):
    torch.manual_seed(0)
    network = ValueNetwork(QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), 1.0), lam=1.0, t_final=1.0, width=8, dtype=F64)
    starts = GaussianStarts(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64), latest=0.5)
    return ValueTrainer(network, LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64), 1.0), None, starts, config,
                        checkpoint=checkpoint)


def test_a_configuration_of_numpy_numbers_writes_a_checkpoint_it_resumes_from(tmp_path):
    """Numbers from numpy (a sweep's np.logspace, a seed array) are stored as Python numbers: torch's
    safe loader refuses numpy scalars, so the checkpoint could not be read back."""
    config = TrainingConfig(steps=np.int64(4), paths=8, dt=np.float64(0.25), lr=np.float64(3e-3), exploration=np.float32(0.1),
                            seed=np.int64(3))
    assert type(config.steps) is int and type(config.lr) is float and type(config.exploration) is float and type(config.seed) is int
    path = tmp_path / "value.pt"
    first = brownian_trainer(config, path)
    first.train()
    again = brownian_trainer(TrainingConfig(steps=4, paths=8, dt=0.25, lr=3e-3, exploration=float(np.float32(0.1)), seed=3), path)
    assert again.resume() and again.step == 4
    for a, b in zip(first.network.state_dict().values(), again.network.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_the_trainer_refuses_tasks_of_another_dtype_non_finite_normalisation_states_and_names_restart_noise():
    net = conditioned()
    dynamics, noise = TeamDynamics.replicate(Unicycle(), 2), ControlNoise(torch.tensor([0.5, 0.3] * 2, dtype=F64), 0.3)
    starts = BoxStarts([-1.0, -1.0, 0.2, -0.5] * 2, [1.0, 1.0, 0.5, 0.5] * 2, dtype=F64)
    config = TrainingConfig(steps=2, paths=8, dt=0.25)
    with pytest.raises(TypeError, match="dtype mismatch: network is torch.float64 but tasks is torch.float32"):
        ValueTrainer(net, dynamics, noise, None, starts, config, tasks=BoxTasks([1.0, -1.0], [2.0, 1.0], repeat=2))
    tasks = BoxTasks([1.0, -1.0], [2.0, 1.0], repeat=2, dtype=F64)
    with pytest.raises(ValueError, match="normalise_from must be finite"):
        ValueTrainer(net, dynamics, noise, None, starts, config, tasks=tasks, normalise_from=torch.full((4, 8), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match=r"restart_noise: per-channel values must be a number, 8 values, or a per-member pattern"):
        ValueTrainer(net, dynamics, noise, None, starts, TrainingConfig(steps=2, paths=8, dt=0.25, restart_noise=(0.1, 0.2, 0.3)),
                     tasks=tasks)


def team_trainer(values, starts, noise=None):
    graph, _, _, _, running = pair_problem()
    return TeamClosedLoopTrainer(graph, Unicycle(), ControlNoise(SIGMA, 0.5) if noise is None else noise, values, {1: running, 2: running},
                                 starts, steps=1, paths=4, lr=1e-3, lr_final=1e-4, clip=10.0, dt=0.25)  # fmt: skip


def test_the_team_trainer_refuses_parts_that_do_not_fit_naming_them():
    _, _, _, pair, _ = pair_problem()
    start = torch.tensor([0.0, 0.5, 0.5, 0.1, 0.0, -0.5, 0.4, -0.1], dtype=F64)
    spread = torch.full((8,), 0.05, dtype=F64)
    with pytest.raises(TypeError, match="dtype mismatch: .* is torch.float64 but starts is torch.float32"):
        team_trainer({1: pair, 2: pair}, GaussianStarts(start.float(), spread.float()))
    with pytest.raises(TypeError, match="dtype mismatch: .* is torch.float64 but noise is torch.float32"):
        team_trainer({1: pair, 2: pair}, GaussianStarts(start, spread), ControlNoise(SIGMA.float(), 0.5))
    with pytest.raises(ValueError, match=r"starts give nx = 6 states, the team's stacked state has 2 × 4 = 8"):
        team_trainer({1: pair, 2: pair}, GaussianStarts(start[:6], spread[:6]))
    one = DistanceFinalCost(torch.tensor([[[3.0, 1.0]], [[2.0, 2.0]]], dtype=F64), scale=2.0, dtype=F64)
    alone = ValueNetwork(one, lam=0.5, t_final=2.0, width=8, dtype=F64)
    with pytest.raises(ValueError, match=r"subsystem 2's value takes nx = 4, its subsystem's joint state has nx = 8"):
        team_trainer({1: pair, 2: alone}, GaussianStarts(start, spread))


def test_a_network_shared_by_two_subsystems_takes_one_adam_step_per_step():
    """Both subsystems of a pair are {1, 2}: one network may serve both. Adam's first step moves every
    entry by at most lr (|m̂|/√v̂ = 1); a parameter listed twice was stepped twice, by up to 2·lr."""
    _, _, _, pair, _ = pair_problem()
    before = [p.detach().clone() for p in pair.parameters()]
    start = torch.tensor([0.0, 0.5, 0.5, 0.1, 0.0, -0.5, 0.4, -0.1], dtype=F64)
    team_trainer({1: pair, 2: pair}, GaussianStarts(start, torch.full((8,), 0.05, dtype=F64))).train()
    moved = max((p.detach() - b).abs().max().item() for p, b in zip(pair.parameters(), before, strict=True))
    assert 0.5e-3 < moved <= 1e-3 * (1 + 1e-9)  # lr = 1e-3


def test_mixed_starts_draw_on_the_device_of_their_parts_and_generator(device):
    """A trainer's generator lives on the network's device: on CUDA the choice of part was drawn
    from CPU weights with a CUDA generator, which torch refuses (on the CPU the draws are unchanged)."""
    parts = [BoxStarts([0.0], [1.0], dtype=F64, device=device), GaussianStarts([5.0], [0.1], latest=0.5, dtype=F64, device=device)]
    x, t = MixedStarts(parts, [0.25, 0.75]).sample(400, torch.Generator(device=device).manual_seed(0))
    assert x.device.type == device.type and x.shape == (400, 1) and t.shape == (400,)
    from_gaussian = (x[:, 0] > 2.5).double().mean().item()
    assert abs(from_gaussian - 0.75) < 4 * (0.75 * 0.25 / 400) ** 0.5  # four binomial standard errors


def test_a_checkpoint_of_another_noise_names_where_it_differs(tmp_path):
    """σ's first entries agree here: the message says where the two differ, not only how they begin."""
    dynamics, final = LinearSDE.brownian(3, dtype=F64), QuadraticFinalCost(GOALS.to(F64), 1.5)
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.5, t_final=2.0, width=8, dtype=F64)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=ControlNoise(torch.tensor([0.5, 0.5, 0.2], dtype=F64), 0.5),
                           running_cost=None)
    other = ControlNoise(torch.tensor([0.5, 0.5, 0.3], dtype=F64), 0.5)
    with pytest.raises(ValueError, match=r"its model noise σ: .* \(most at index \(2, 2\): 0.2 when trained, 0.3 now\)"):
        load_value_network(path, final, dynamics=dynamics, noise=other, running_cost=None)


@pytest.mark.parametrize("cost", [lambda x, t: 0.5 * (x * x).sum(), lambda x, t: 0.5 * (x * x).sum(-1, keepdim=True)])
def test_a_running_cost_of_another_shape_is_refused_before_training(cost):
    """A cost summed over the batch trained silently on wrong increments (left point); one of shape
    (*B, 1) failed inside the loss in a broadcast naming nothing."""
    config = TrainingConfig(steps=2, paths=4, dt=0.25, quadrature="left")
    torch.manual_seed(0)
    network = ValueNetwork(QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), 1.0), lam=1.0, t_final=1.0, width=8, dtype=F64)
    starts = GaussianStarts(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64), latest=0.5)
    with pytest.raises(ValueError, match=r"running_cost must map \(\*B, nx\) to \(\*B,\) = \(2,\) on a \(2, 1\) probe"):
        ValueTrainer(network, LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64), 1.0), cost, starts, config)
    _, _, _, pair, _ = pair_problem()
    graph = pair_problem()[0]
    start = torch.tensor([0.0, 0.5, 0.5, 0.1, 0.0, -0.5, 0.4, -0.1], dtype=F64)
    with pytest.raises(ValueError, match=r"subsystem 1's running cost must map \(\*B, nx\) to \(\*B,\) = \(2,\) on a \(2, 8\) probe"):
        TeamClosedLoopTrainer(graph, Unicycle(), ControlNoise(SIGMA, 0.5), {1: pair, 2: pair}, {1: cost, 2: cost},
                              GaussianStarts(start, torch.full((8,), 0.05, dtype=F64)), steps=1, paths=4, lr=1e-3, lr_final=1e-4,
                              clip=10.0, dt=0.25)  # fmt: skip


def test_times_that_do_not_broadcast_to_the_batch_are_refused():
    """(B, 1) times at (B,) states were broadcast with the batch: one task's values came back (1, B, B)."""
    torch.manual_seed(0)
    one = ValueNetwork(QuadraticFinalCost(GOALS[:1].to(F64), 1.5), lam=0.5, t_final=2.0, width=8, dtype=F64)
    x = torch.randn(5, 3, dtype=F64)
    for call in (one.value, one.value_and_grad, one.log_z):
        with pytest.raises(ValueError, match=r"t must be a number or a tensor broadcastable to the batch \(5,\), got shape \(5, 1\)"):
            call(x, torch.full((5, 1), 0.5, dtype=F64))
    # Times of the batch's shape, or broadcastable to it, give each point its own time.
    t = torch.rand(5, dtype=F64) * 2
    rows = torch.stack([one.value(x[i], float(t[i]))[0] for i in range(5)])
    torch.testing.assert_close(one.value(x, t)[0], rows, rtol=1e-14, atol=1e-14)  # the same numbers, one batch: round-off
    assert one.value(x.expand(2, 5, 3), torch.full((1, 5), 0.5, dtype=F64)).shape == (1, 2, 5)
    family = conditioned()
    params = torch.zeros(4, 4, dtype=F64)
    assert family.value_and_grad(torch.zeros(8, dtype=F64), torch.full((4,), 0.5, dtype=F64), params)[0].shape == (1, 4)
    with pytest.raises(ValueError, match=r"broadcastable to the batch \(4,\), got shape \(4, 1\)"):
        family.value_and_grad(torch.zeros(8, dtype=F64), torch.full((4, 1), 0.5, dtype=F64), params)


def test_a_float32_checkpoint_loads_in_float64_against_the_float64_problem(tmp_path):
    """Its probes were computed in float32: compared to float64's tolerance (1e-9) they always differed,
    and the network was refused as "trained for another problem"."""
    def parts(dtype):
        return (LinearSDE.brownian(3, dtype=dtype), ControlNoise(torch.tensor([0.3, 0.7, 0.2], dtype=dtype), 0.5),
                QuadraticCost(torch.eye(3, dtype=dtype) * 0.3), QuadraticFinalCost(GOALS.to(dtype), 1.5))
    dynamics, noise, running, final = parts(torch.float32)
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.5, t_final=2.0, width=8, dtype=torch.float32)
    torch.nn.init.normal_(network.mlp.head.weight)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=running)
    dynamics, noise, running, final = parts(F64)
    loaded = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=running, dtype=F64)
    x = torch.randn(5, 3, dtype=F64)
    # The float32 weights exactly, evaluated in float64 against float32: float32 round-off of values of size ~10.
    torch.testing.assert_close(loaded.value(x, 0.7), network.value(x.float(), 0.7).double(), rtol=1e-5, atol=1e-5)


def test_a_network_moved_to_another_dtype_takes_its_final_cost_along():
    """After .to(float32) the final cost stayed float64: V came back float64 and ∇V float32."""
    net = value()
    x = torch.randn(5, 3, dtype=F64)
    v64, g64 = net.value_and_grad(x, 0.7)
    net.to(torch.float32)
    v32, g32 = net.value_and_grad(x.float(), 0.7)
    assert (v32.dtype, g32.dtype, net.final_cost.dtype) == (torch.float32, torch.float32, torch.float32)
    # The same function in float32: float32 round-off of values of size ~10.
    torch.testing.assert_close(v32.double(), v64, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(g32.double(), g64, rtol=1e-5, atol=1e-5)
    with torch.inference_mode():
        control = LearnedDesirability(net, LinearSDE.brownian(3), ControlNoise(torch.ones(3), 0.5)).estimate(x.float(), 0.7)
    assert control.log_z.dtype == control.control.dtype == torch.float32


def test_a_final_cost_of_another_dtype_than_the_network_is_refused_naming_both():
    """Built so, V came back in the final cost's dtype and ∇V in the network's."""
    net = ValueNetwork(QuadraticFinalCost(GOALS.to(F64), 1.5), lam=0.5, t_final=2.0, width=8, dtype=torch.float32)
    with pytest.raises(TypeError, match="dtype mismatch: network is torch.float32 but final_cost is torch.float64"):
        net.value_and_grad(torch.zeros(2, 3), 0.5)
    starts = GaussianStarts(torch.zeros(3), torch.ones(3))
    with pytest.raises(TypeError, match="dtype mismatch: network is torch.float32 but final_cost is torch.float64"):
        ValueTrainer(net, LinearSDE.brownian(3), ControlNoise(torch.ones(3), 0.5), None, starts, TrainingConfig(steps=1, paths=4, dt=0.5))
