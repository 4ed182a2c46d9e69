"""Team closed loop: own blocks, simultaneous moves, parallel episodes, errors, path cost."""

import math

import pytest
import torch

from torch_lsoc._graph import AgentGraph
from torch_lsoc.continuous import LinearSDE, QuadraticFinalCost, path_cost, run_team, subsystem_controllers
from torch_lsoc.models import Unicycle

from .oracles import F64
from .team_fixtures import GRAPH, STARTS, TARGETS, controllers, costs

DISTURBANCE = torch.tensor([0.05, 0.025], dtype=F64)


def test_each_agent_applies_its_own_block_and_all_move_at_once():
    policies = controllers(TARGETS[:1], seed=0)
    traj = run_team(GRAPH, Unicycle(), policies, STARTS, dt=0.1, n_steps=6, disturbance=DISTURBANCE,
                    generator=torch.Generator().manual_seed(1))
    assert traj.states.shape == (7, 3, 4) and traj.controls.shape == (6, 3, 2)
    for agent, members in GRAPH.subsystems().items():
        block = traj.joint_controls[agent].unflatten(-1, (len(members), 2))[:, members.index(agent)]
        assert torch.equal(traj.controls[:, agent - 1], block)
    assert traj.joint_controls[2].shape == (6, 6)
    assert torch.all(torch.isfinite(traj.log_z)) and torch.all((traj.ess >= 1 - 1e-9) & (traj.ess <= 64 + 1e-9))
    # Positions move by the pre-step kinematics only (noise enters v, φ): all agents stepped together.
    step = Unicycle().drift(traj.states[0], 0.0)[:, :2] * 0.1
    assert torch.allclose(traj.states[1, :, :2], traj.states[0, :, :2] + step, atol=1e-14)
    assert torch.equal(traj.subsystem_states(2)[0], STARTS.flatten())


def test_parallel_episodes_share_the_loop():
    policies = controllers(TARGETS[:1], seed=0, n_rollouts=16, horizon=4)
    x0 = STARTS.expand(5, 3, 4)
    traj = run_team(GRAPH, Unicycle(), policies, x0, dt=0.1, n_steps=3, disturbance=DISTURBANCE)
    assert traj.states.shape == (4, 5, 3, 4) and traj.log_z.shape == (3, 5, 3)
    assert traj.recording(episode=2).controls[1].shape == (3, 4)
    with pytest.raises(ValueError, match="pass episode="):
        traj.recording()


def test_receding_horizon_drives_brownian_agent_to_its_goal():
    graph = AgentGraph(1, [])
    agent = LinearSDE.brownian(2, dtype=F64)
    goal = torch.tensor([[2.0, -1.0]], dtype=F64)
    policies = subsystem_controllers(graph, agent, {}, {1: QuadraticFinalCost(goal, 5.0)}, torch.tensor([0.5, 0.5], dtype=F64),
                                     horizon=10, dt=0.1, n_rollouts=256, generator=torch.Generator().manual_seed(0))
    traj = run_team(graph, agent, policies, torch.zeros(1, 2, dtype=F64), dt=0.1, n_steps=40,
                    disturbance=torch.tensor([0.05, 0.05], dtype=F64), generator=torch.Generator().manual_seed(1))
    assert (traj.states[-1, 0] - goal[0]).norm() < 0.2 * goal.norm()


def test_run_team_rejects_bad_input():
    policies = controllers(TARGETS[:1], seed=0, n_rollouts=4, horizon=2)
    kw = dict(dt=0.1, n_steps=2, disturbance=DISTURBANCE)
    with pytest.raises(ValueError, match=r"x0 must have shape \(N, nx_a\) = \(3, 4\)"):
        run_team(GRAPH, Unicycle(), policies, STARTS[:2], **kw)
    with pytest.raises(ValueError, match="x0 must be finite"):
        run_team(GRAPH, Unicycle(), policies, STARTS.clone().fill_(math.nan), **kw)
    with pytest.raises(ValueError, match=r"no policy for agents \[3\]"):
        run_team(GRAPH, Unicycle(), {1: policies[1], 2: policies[2]}, STARTS, **kw)
    with pytest.raises(ValueError, match=r"agent 1's subsystem \(1, 2\) has joint \(nx, nu\) = \(8, 4\)"):
        run_team(GRAPH, Unicycle(), {1: policies[2], 2: policies[2], 3: policies[3]}, STARTS, **kw)
    with pytest.raises(ValueError, match="disturbance must be non-negative"):
        run_team(GRAPH, Unicycle(), policies, STARTS, dt=0.1, n_steps=2, disturbance=torch.tensor([-0.1, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="n_steps must be a positive integer"):
        run_team(GRAPH, Unicycle(), policies, STARTS, dt=0.1, n_steps=0, disturbance=DISTURBANCE)
    with pytest.raises(ValueError, match="dt must be finite and positive"):
        run_team(GRAPH, Unicycle(), policies, STARTS, dt=-1.0, n_steps=2, disturbance=DISTURBANCE)


def test_non_finite_state_during_the_run_is_an_error():
    class Exploding:
        nu, nx = 4, 8

        def reset(self):
            pass

        def act(self, x, t):
            from torch_lsoc.continuous import PolicyStep
            return PolicyStep(torch.full_like(x[..., :4], math.inf), x[..., 0] * 0, None, None)

    policies = controllers(TARGETS[:1], seed=0, n_rollouts=4, horizon=2)
    policies[3] = Exploding()
    with pytest.raises(RuntimeError, match=r"non-finite at step 1 .* for agents \[3\]"):
        run_team(GRAPH, Unicycle(), policies, STARTS, dt=0.1, n_steps=2, disturbance=DISTURBANCE)


def test_path_cost_left_point_rule():
    states = torch.arange(4, dtype=F64).reshape(4, 1, 1).expand(4, 2, 1)
    controls = torch.ones(3, 2, 1, dtype=F64)
    h = QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), 2.0)
    cost = path_cost(states, controls, 0.5, running_cost=lambda x, t: x[..., 0], control_weight=torch.eye(1, dtype=F64) * 4, final_cost=h)
    # q: (0 + 1 + 2)·0.5; ½uᵀRu: 3·½·4·0.5; h(3) = ½·2·9.
    assert torch.allclose(cost, torch.full((1, 2), 1.5 + 3.0 + 9.0, dtype=F64))


def test_team_run_and_offline_replay_follow_the_device(device):
    from torch_lsoc.continuous import ComposedPolicy, RecordedDesirability

    graph = AgentGraph(2, [(1, 2)])
    agent = LinearSDE.brownian(2, dtype=F64, device=device)
    goals = torch.tensor([[1.0, 0.0, 0.0, 1.0]], dtype=F64, device=device)
    final = {a: QuadraticFinalCost(goals, 2.0) for a in graph.agents}
    policies = subsystem_controllers(graph, agent, {}, final, torch.tensor([0.5, 0.5], dtype=F64, device=device),
                                     horizon=5, dt=0.1, n_rollouts=32, generator=torch.Generator(device=device).manual_seed(0))
    x0 = torch.zeros(2, 2, dtype=F64, device=device)
    kw = dict(dt=0.1, n_steps=5, disturbance=torch.tensor([0.05, 0.05], dtype=F64, device=device))
    run = run_team(graph, agent, policies, x0, generator=torch.Generator(device=device).manual_seed(1), **kw)
    assert run.states.device.type == device.type
    rec = run.recording()
    replay = run_team(graph, agent, {a: ComposedPolicy(RecordedDesirability([rec], a), torch.zeros(1, dtype=F64, device=device))
                                     for a in graph.agents}, x0, generator=torch.Generator(device=device).manual_seed(1), **kw)
    assert torch.allclose(replay.states, run.states, rtol=1e-12, atol=1e-12)


def test_path_cost_refuses_states_that_are_not_one_more_than_the_controls():
    with pytest.raises(ValueError, match=r"states must be \(n\+1, \*E, nx\) for controls \(n, \*E, nu\): got \(11, 2, 1\) and \(5, 2, 1\)"):
        path_cost(torch.zeros(11, 2, 1, dtype=F64), torch.zeros(5, 2, 1, dtype=F64), 0.1)


def test_subsystem_controllers_take_one_agents_noise_per_channel_and_name_another_length():
    # [0.1] for a 2-channel agent failed as the stacked model's "noise has nu = 2 control channels
    # but dynamics has nu = 4", which does not say that one value was given per two channels.
    running, final = costs(TARGETS)
    kw = dict(lam=5.0, horizon=2, dt=0.1, n_rollouts=4)
    with pytest.raises(ValueError, match=r"noise_sigma must give one agent's model noise, one value per control channel \(nu = 2\), got \[0.1\]"):
        subsystem_controllers(GRAPH, Unicycle(), running, final, [0.1], **kw)
    one = subsystem_controllers(GRAPH, Unicycle(), running, final, 0.3, **kw)
    assert torch.equal(one[2].estimator.noise.sigma_diagonal, torch.full((6,), 0.3, dtype=F64))
