"""The team's closed loop: against the subsystem's own closed loop where they must agree, and its training."""

import copy

import pytest
import torch

from torch_lsoc import AgentGraph
from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, GoalDistanceCost, TeamDynamics
from torch_lsoc.continuous.learned import (
    GaussianStarts,
    TeamClosedLoopTrainer,
    ValueNetwork,
    actuated_coordinates,
    closed_loop_costs,
    save_checkpoint,
    team_closed_loop_costs,
)
from torch_lsoc.models import Unicycle

F64 = torch.float64
SIGMA = torch.tensor([0.3, 0.2], dtype=F64)


def pair_problem(seed=0):
    """Two unicycles that are each other's only neighbour: both subsystems are the pair {1, 2}."""
    graph = AgentGraph(2, [(1, 2)])
    team = TeamDynamics.replicate(Unicycle(), 2)
    noise = ControlNoise(SIGMA.repeat(2), 0.5)
    final = DistanceFinalCost(torch.tensor([[[3.0, 1.0], [3.0, -1.0]], [[2.0, 2.0], [2.0, 0.0]]], dtype=F64), scale=2.0, dtype=F64)
    running = GoalDistanceCost(2, [0, 1], torch.tensor([[2.5, 0.0], [2.5, 0.0]], dtype=F64), 0.1, dtype=F64)
    torch.manual_seed(seed)
    value = ValueNetwork(final, lam=0.5, t_final=2.0, width=16, dtype=F64,
                         actuated=actuated_coordinates(team, torch.ones(1, 8, dtype=F64)), actuated_scale=0.1)
    with torch.no_grad():
        for p in value.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return graph, team, noise, value, running


def test_a_pair_that_follows_one_value_is_that_subsystems_own_closed_loop():
    graph, team, noise, value, running = pair_problem()
    x0 = torch.tensor([[0.0, 0.5, 0.5, 0.1], [0.0, -0.5, 0.4, -0.1]], dtype=F64).expand(6, 2, 4).clone()
    follows = torch.arange(6) % 2
    costs, paths = team_closed_loop_costs(graph, Unicycle(), ControlNoise(SIGMA, 0.5), {1: value, 2: value}, {1: running, 2: running},
                                          x0, dt=0.1, n_steps=20, follows=follows, generator=torch.Generator().manual_seed(3))
    own, own_paths = closed_loop_costs(value, team, noise, running, x0.flatten(1), torch.zeros(6, dtype=torch.long), dt=0.1, n_steps=20,
                                       params=None, follows=follows, generator=torch.Generator().manual_seed(3))
    # The same Euler steps, controls and noise in another order of products: float64 round-off.
    for j in (1, 2):
        torch.testing.assert_close(costs[j], own, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(paths[j].states, own_paths.states, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(paths[j].controls, own_paths.controls, rtol=1e-12, atol=1e-12)
    assert costs[1].requires_grad


@pytest.mark.parametrize("bad, message", [
    (lambda x0: x0.float(), r"dtype mismatch: noise is torch.float64 but x0 is torch.float32"),
    (lambda x0: x0.flatten(1), r"x0 must be a \(B, A, nx_a\) tensor, got \(6, 8\)"),
])
def test_a_start_of_another_dtype_or_shape_is_refused_by_name(bad, message):
    graph, _, _, value, running = pair_problem()
    x0 = torch.zeros(6, 2, 4, dtype=F64)
    with pytest.raises((TypeError, ValueError), match=message):
        team_closed_loop_costs(graph, Unicycle(), ControlNoise(SIGMA, 0.5), {1: value, 2: value}, {1: running, 2: running},
                               bad(x0), dt=0.1, n_steps=2, follows=torch.zeros(6, dtype=torch.long))


def test_a_pair_with_a_non_diagonal_sigma_is_that_subsystems_own_closed_loop():
    """The pair check with correlated channels: the team's controls and costs use the σ its paths are driven with."""
    graph, team, _, value, running = pair_problem()
    sigma = torch.tensor([[0.3, 0.0], [0.15, 0.2]], dtype=F64)
    x0 = torch.tensor([[0.0, 0.5, 0.5, 0.1], [0.0, -0.5, 0.4, -0.1]], dtype=F64).expand(4, 2, 4).clone()
    follows = torch.arange(4) % 2
    costs, paths = team_closed_loop_costs(graph, Unicycle(), ControlNoise(sigma, 0.5), {1: value, 2: value}, {1: running, 2: running},
                                          x0, dt=0.1, n_steps=10, follows=follows, generator=torch.Generator().manual_seed(3))
    own, own_paths = closed_loop_costs(value, team, ControlNoise(torch.block_diag(sigma, sigma), 0.5), running, x0.flatten(1),
                                       torch.zeros(4, dtype=torch.long), dt=0.1, n_steps=10, params=None, follows=follows,
                                       generator=torch.Generator().manual_seed(3))
    # As above: float64 round-off.
    for j in (1, 2):
        torch.testing.assert_close(costs[j], own, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(paths[j].controls, own_paths.controls, rtol=1e-12, atol=1e-12)


def test_a_chain_agent_applies_only_its_own_subsystems_control():
    """Three agents in a chain, agent 2 on one value and agents 1, 3 on another: each agent's control in
    the paths is its own subsystem's value's control for that agent."""
    graph = AgentGraph(3, [(1, 2), (2, 3)])
    final3 = DistanceFinalCost(torch.tensor([[[3.0, 1.0], [3.0, 0.0], [3.0, -1.0]]], dtype=F64), scale=2.0, dtype=F64)
    final2 = DistanceFinalCost(torch.tensor([[[3.0, 1.0], [3.0, 0.0]]], dtype=F64), scale=2.0, dtype=F64)
    torch.manual_seed(1)
    values = {j: ValueNetwork(final3 if j == 2 else final2, lam=0.5, t_final=1.0, width=8, dtype=F64) for j in (1, 2, 3)}
    with torch.no_grad():
        for v in values.values():
            for p in v.parameters():
                p.add_(0.3 * torch.randn_like(p))
    running = {j: (lambda x, t: x.new_zeros(x.shape[:-1])) for j in (1, 2, 3)}
    x0 = torch.randn(4, 3, 4, dtype=F64)
    _, paths = team_closed_loop_costs(graph, Unicycle(), ControlNoise(SIGMA, 0.5), values, running, x0, dt=0.25, n_steps=4,
                                      follows=torch.zeros(4, dtype=torch.long), generator=torch.Generator().manual_seed(0))
    joint = paths[2]  # subsystem 2 holds all three agents
    for n in range(4):
        x = joint.states[n]
        for j, place, columns in ((1, 0, [0, 1, 2, 3, 4, 5, 6, 7]), (2, 1, list(range(12))), (3, 1, list(range(4, 12)))):
            _, grad = values[j].value_and_grad(x[:, columns], n * 0.25)
            u = TeamDynamics.replicate(Unicycle(), len(columns) // 4).control_adjoint(x[:, columns], -grad[0] / 0.5) @ torch.diag(
                (SIGMA ** 2).repeat(len(columns) // 4))
            torch.testing.assert_close(joint.controls[n][:, 2 * (j - 1): 2 * j], u[:, 2 * place: 2 * place + 2], rtol=1e-12, atol=1e-12)


def test_training_lowers_the_team_cost_and_resumes_where_it_stopped(tmp_path):
    graph, team, noise, value, running = pair_problem()
    other = pair_problem(seed=1)[3]
    start = torch.tensor([0.0, 0.5, 0.5, 0.1, 0.0, -0.5, 0.4, -0.1], dtype=F64)

    def trainer(values, checkpoint=None, steps=12, callback=None):
        return TeamClosedLoopTrainer(graph, Unicycle(), ControlNoise(SIGMA, 0.5), values, {1: running, 2: running},
                                     GaussianStarts(start, torch.full((8,), 0.05, dtype=F64)), steps=steps, paths=32, lr=3e-3,
                                     lr_final=3e-4, clip=10.0, dt=0.1, seed=4, checkpoint=checkpoint, checkpoint_every=3,
                                     callback=callback)  # fmt: skip

    whole = {1: copy.deepcopy(value), 2: copy.deepcopy(other)}
    history = trainer(whole).train()
    first, last = sum(history.cost[1][:3]) + sum(history.cost[2][:3]), sum(history.cost[1][-3:]) + sum(history.cost[2][-3:])
    assert last < first  # the team pays less after training
    # Killed after step 7 (its checkpoint holds step 6), then started again from the checkpoint.
    parts = {1: copy.deepcopy(value), 2: copy.deepcopy(other)}

    def stop(step, record):
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        trainer(parts, tmp_path / "state.pt", callback=stop).train()
    again = {1: copy.deepcopy(value), 2: copy.deepcopy(other)}
    resumed = trainer(again, tmp_path / "state.pt").train()
    assert resumed.loss == history.loss
    for j in (1, 2):
        for a, b in zip(again[j].parameters(), whole[j].parameters(), strict=True):
            assert torch.equal(a, b)


def pair_trainer(values, checkpoint, running, sigma=SIGMA, **changed):
    settings = {"steps": 4, "paths": 8, "lr": 3e-3, "lr_final": 3e-4, "clip": 10.0, "dt": 0.25, "seed": 4} | changed
    start = torch.tensor([0.0, 0.5, 0.5, 0.1, 0.0, -0.5, 0.4, -0.1], dtype=F64)
    return TeamClosedLoopTrainer(AgentGraph(2, [(1, 2)]), Unicycle(), ControlNoise(sigma, 0.5), values, {1: running, 2: running},
                                 GaussianStarts(start, torch.full((8,), 0.05, dtype=F64)), checkpoint=checkpoint, **settings)  # fmt: skip


@pytest.mark.parametrize("changed", [{"seed": 123}, {"lr": 0.1}, {"paths": 16}, {"steps": 1}, {"dt": 0.5}])
def test_a_state_of_another_configuration_is_refused_naming_it(tmp_path, changed):
    _, _, _, value, running = pair_problem()
    path = tmp_path / "state.pt"
    pair_trainer({1: copy.deepcopy(value), 2: copy.deepcopy(value)}, path, running).train()
    values = {1: copy.deepcopy(value), 2: copy.deepcopy(value)}
    with pytest.raises(ValueError, match=rf"another configuration \({next(iter(changed))} differ\)"):
        pair_trainer(values, path, running, **changed).resume()
    assert all(torch.equal(a, b) for a, b in zip(values[1].parameters(), value.parameters(), strict=True))


def test_a_state_of_another_network_or_problem_is_refused_before_any_value_changes(tmp_path):
    _, _, _, value, running = pair_problem()
    path = tmp_path / "state.pt"
    pair_trainer({1: copy.deepcopy(value), 2: copy.deepcopy(value)}, path, running).train()
    other = pair_problem(seed=1)[3]
    blended = ValueNetwork(value.final_cost, lam=0.5, t_final=2.0, width=16, dtype=F64, actuated=value.actuated.tolist(), actuated_scale=0.1,
                           final_blend=0.3)  # fmt: skip
    values = {1: copy.deepcopy(other), 2: blended}
    with pytest.raises(ValueError, match=r"subsystem 2's value: holds another network \(final_blend: None when trained, 0.3 now\)"):
        pair_trainer(values, path, running).resume()
    assert all(torch.equal(a, b) for a, b in zip(values[1].parameters(), other.parameters(), strict=True))
    with pytest.raises(ValueError, match="subsystem 1's value: was trained for another problem: its model noise σ"):
        pair_trainer({1: copy.deepcopy(other), 2: copy.deepcopy(other)}, path, running, 2 * SIGMA).resume()


def test_a_truncated_or_foreign_state_file_is_refused_naming_it(tmp_path):
    _, team, noise, value, running = pair_problem()
    path = tmp_path / "state.pt"
    pair_trainer({1: copy.deepcopy(value), 2: copy.deepcopy(value)}, path, running).train()
    (tmp_path / "half.pt").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="half.pt is not a readable team closed-loop training state"):
        pair_trainer({1: copy.deepcopy(value), 2: copy.deepcopy(value)}, tmp_path / "half.pt", running).resume()
    save_checkpoint(tmp_path / "value.pt", value, dynamics=team, noise=noise, running_cost=running)
    with pytest.raises(ValueError, match="value.pt is not a torch_lsoc team closed-loop training state"):
        pair_trainer({1: copy.deepcopy(value), 2: copy.deepcopy(value)}, tmp_path / "value.pt", running).resume()
