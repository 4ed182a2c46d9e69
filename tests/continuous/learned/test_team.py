"""Learned values in the team's own closed loop: one run per task, and each subsystem's states as training starts."""

import pytest
import torch

from torch_lsoc import AgentGraph
from torch_lsoc.continuous import ControlNoise, LinearSDE
from torch_lsoc.continuous._estimate import DesirabilityEstimate
from torch_lsoc.continuous.learned import component_team_runs, subsystem_models, team_starts
from torch_lsoc.models import Unicycle

from ..oracles import F64

GRAPH = AgentGraph(3, [(1, 2), (2, 3)])  # subsystems {1, 2}, {1, 2, 3}, {2, 3}
DT, STEPS = 0.1, 5


class ConstantControls:
    """``F`` tasks; task ``f`` drives every member at ``speed[f]`` (``log Z`` flat): a model whose
    closed loop is known exactly."""

    def __init__(self, n_members: int, speeds):
        self.speeds = torch.tensor(speeds, dtype=F64)
        self.n_tasks, self.nx, self.nu = len(speeds), n_members, n_members

    def estimate(self, x, t):
        control = self.speeds.reshape(-1, *(1,) * x.ndim) * torch.ones_like(x)
        return DesirabilityEstimate(log_z=torch.zeros(self.n_tasks, *x.shape[:-1], dtype=F64), control=control)


def runs(speeds_of=lambda j: (1.0, -2.0), episodes: int = 3):
    values = {j: ConstantControls(len(m), speeds_of(j)) for j, m in GRAPH.subsystems().items()}
    x0 = torch.zeros(episodes, 3, 1, dtype=F64)
    return component_team_runs(GRAPH, LinearSDE.brownian(1, dtype=F64), values, x0, dt=DT, n_steps=STEPS,
                               disturbance=torch.zeros(1, dtype=F64))


def test_each_run_follows_one_task_of_every_subsystem():
    """Agent j moves at its own subsystem's speed of task f, so at t the state is speed · t exactly."""
    speeds = {1: (1.0, -2.0), 2: (3.0, 0.5), 3: (-1.0, 4.0)}
    for f, run in enumerate(runs(lambda j: speeds[j])):
        expected = torch.tensor([speeds[j][f] for j in (1, 2, 3)], dtype=F64) * run.times.reshape(-1, 1)
        assert torch.allclose(run.states[..., 0], expected.unsqueeze(1).expand(-1, 3, -1), rtol=0, atol=1e-12)


def test_starts_are_the_subsystems_joint_states_at_their_times():
    team = runs(lambda j: (float(j), -float(j)))
    starts = team_starts(team, 3)  # subsystem {2, 3}: (x_2, x_3)
    x, t = starts.sample(200, torch.Generator().manual_seed(0))
    step = torch.round(t / DT).long()
    assert bool((step < STEPS).all())  # the final state is never a start
    speed_2, speed_3 = torch.tensor([2.0, -2.0], dtype=F64), torch.tensor([3.0, -3.0], dtype=F64)
    # A start is (speed_2, speed_3) · t of task 1's run or of task 2's: the two rows of the candidates.
    candidates = torch.stack((speed_2, speed_3), -1).unsqueeze(1) * t.reshape(1, -1, 1)  # (F, n, 2)
    assert bool(((candidates - x).abs().amax(-1) < 1e-12).any(0).all())
    assert ((candidates[0] - x).abs().amax(-1) < 1e-12).any() and ((candidates[1] - x).abs().amax(-1) < 1e-12).any()


def test_unbatched_runs_give_one_episode_each():
    values = {j: ConstantControls(len(m), (1.0,)) for j, m in GRAPH.subsystems().items()}
    team = component_team_runs(GRAPH, LinearSDE.brownian(1, dtype=F64), values, torch.zeros(3, 1, dtype=F64), dt=DT,
                               n_steps=STEPS, disturbance=torch.zeros(1, dtype=F64))
    assert team_starts(team, 2).states.shape == (STEPS + 1, 1, 3)


def test_bad_arguments_are_refused():
    agent, x0, kw = LinearSDE.brownian(1, dtype=F64), torch.zeros(3, 1, dtype=F64), dict(dt=DT, n_steps=STEPS, disturbance=torch.zeros(1, dtype=F64))
    values = {j: ConstantControls(len(m), (1.0, 2.0)) for j, m in GRAPH.subsystems().items()}
    with pytest.raises(ValueError, match="one learned model per agent"):
        component_team_runs(GRAPH, agent, {1: values[1], 2: values[2]}, x0, **kw)
    with pytest.raises(ValueError, match="same number of tasks"):
        component_team_runs(GRAPH, agent, {**values, 3: ConstantControls(2, (1.0,))}, x0, **kw)
    with pytest.raises(ValueError, match="at least one"):
        team_starts([], 1)
    short = component_team_runs(GRAPH, agent, values, x0, dt=DT, n_steps=STEPS - 1, disturbance=kw["disturbance"])
    with pytest.raises(ValueError, match="one time grid"):
        team_starts(runs()[:1] + short, 1)


def test_subsystem_noise_keeps_each_members_full_sigma():
    """A non-diagonal agent σ: each subsystem's σσᵀ and R are the block diagonals of the agent's, written out."""
    sigma = torch.tensor([[0.5, 0.0], [0.3, 0.4]], dtype=F64)
    agent = ControlNoise(sigma, lam=0.5)
    cov = sigma @ sigma.T  # [[0.25, 0.15], [0.15, 0.25]]
    for j, (dynamics, noise) in subsystem_models(GRAPH, Unicycle(), agent).items():
        M = len(GRAPH.subsystems()[j])
        expected_cov = torch.zeros(2 * M, 2 * M, dtype=F64)
        for a in range(M):
            expected_cov[2 * a: 2 * a + 2, 2 * a: 2 * a + 2] = cov
        assert dynamics.nu == noise.nu == 2 * M
        # Products and one 2×2 inverse per block in float64: round-off.
        torch.testing.assert_close(noise.covariance, expected_cov, rtol=0, atol=1e-15)
        torch.testing.assert_close(noise.control_weight, 0.5 * torch.linalg.inv(expected_cov), rtol=1e-13, atol=1e-13)
        g = torch.arange(1.0, 2 * M + 1, dtype=F64)  # a Bᵀ∇log Z: the control σσᵀ g mixes each member's two channels
        torch.testing.assert_close(noise.covariance @ g, expected_cov @ g, rtol=0, atol=1e-14)


def test_subsystem_models_refuse_a_joint_noise():
    with pytest.raises(ValueError, match="one agent's model noise"):
        subsystem_models(GRAPH, Unicycle(), ControlNoise(torch.ones(4, dtype=F64), 1.0))
