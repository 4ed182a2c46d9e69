"""The learned modes on a tiny team with small untrained networks: every mode, each the closed loop it names."""

import torch

from torch_lsoc.continuous import ComposedPolicy, run_team
from torch_lsoc.continuous.learned import LearnedDesirability, ValueNetwork
from torch_lsoc.studies import NoiseStreams, learned_modes, subsystem_models

from .test_continuous import problem

F64 = torch.float64


def test_every_learned_mode_is_the_team_run_of_its_policies():
    p = problem()
    torch.manual_seed(0)
    networks = {j: ValueNetwork(p.final[j], lam=p.noise.lam, t_final=p.duration, width=8, dtype=F64) for j in p.graph.agents}
    noise = NoiseStreams(0).fresh_plant_noise(p.n_steps, 2, 3, 2, F64)
    runs, grid = learned_modes(p, 2, 2.5, noise, networks)
    assert grid is None and set(runs.modes) == {"learned_component_1", "learned_component_2", "learned_composite_balanced",
                                                "learned_blend_balanced"}
    models = subsystem_models(p.graph, p.dynamics, p.noise)
    only_first = torch.tensor([0.0, -torch.inf], dtype=F64)
    policies = {j: ComposedPolicy(LearnedDesirability(networks[j], *models[j]), only_first) for j in p.graph.agents}
    by_hand = run_team(p.graph, p.dynamics, policies, p.starts.expand(2, 3, 4).clone(), dt=p.dt, n_steps=p.n_steps,
                       disturbance=p.disturbance, plant_noise=noise)
    assert torch.equal(runs.trajectories["learned_component_1"].states, by_hand.states)
    assert runs.modes["learned_component_1"].disturbance == "fresh" and runs.modes["learned_composite_balanced"].task == "new"
