"""Team rounds: their settings' refusals, a round's training configuration, its runs and their success."""

import math
from dataclasses import replace

import pytest
import torch

from torch_lsoc.continuous import TeamTrajectory
from torch_lsoc.continuous.learned import ConditionedValueNetwork, TrainingConfig, ValueNetwork
from torch_lsoc.studies import NoiseStreams, TeamRounds, target_family, team_success
from torch_lsoc.studies._team_rounds import round_runs, team_training

from .test_continuous import problem

F64 = torch.float64
TEAM = TeamRounds(rounds=2, episodes=3, targets=2, steps=5, relative_entropy_steps=1, lr=1e-4, share=0.5,
                  noise=[0.5, 0.5, 0.1, 0.1], closed_loop_noise=[0.1, 0.1, 0.0, 0.0], radius=2.5)  # fmt: skip


@pytest.mark.parametrize(("changes", "message"), [
    ({"rounds": -1}, "team.rounds must be a non-negative integer, got -1"),
    ({"episodes": 0}, "team.episodes must be a positive integer, got 0"),
    ({"steps": True}, "team.steps must be a positive integer, got True"),
    ({"share": 0.0}, r"team.share must be in \(0, 1\]"),
    ({"closed_loop_noise": [1.0, -1.0, 0.0, 0.0]}, "team.closed_loop_noise must give one s.d. >= 0"),
    ({"radius": 0.0}, "team.radius must be positive"),
])  # fmt: skip
def test_bad_settings_are_refused_naming_them(changes, message):
    with pytest.raises(ValueError, match=message):
        replace(TEAM, **changes).check(4)


def test_a_rounds_training_is_the_first_with_its_steps_rate_and_own_stream():
    first = TrainingConfig(steps=100, relative_entropy_steps=20, lr=1e-3, relative_entropy_lr=1e-3, seed=7)
    second = team_training(first, TEAM, 2)
    assert (second.steps, second.relative_entropy_steps, second.lr, second.relative_entropy_lr, second.seed) == (5, 1, 1e-4, 1e-4, 2007)
    assert replace(second, steps=100, relative_entropy_steps=20, lr=1e-3, relative_entropy_lr=1e-3, seed=7) == first


def test_success_is_the_share_of_episodes_with_every_agent_within_the_radius():
    final = torch.tensor([[[0.0, 0.0], [1.0, 1.0]], [[0.0, 0.0], [3.0, 0.0]], [[0.5, 0.0], [2.4, 0.0]]], dtype=F64)  # (E, N, 2)
    states = torch.cat([torch.zeros(1, 3, 2, 4, dtype=F64), torch.cat([final, torch.zeros(3, 2, 2, dtype=F64)], -1)[None]])
    run = TeamTrajectory(torch.arange(2.0), states, None, {}, None, None, {}, None)
    target = torch.zeros(2, dtype=F64)
    assert team_success([run], target[None], 2.5) == [2 / 3]  # episode 1's second agent is 3 m away
    assert team_success([run, run], torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=F64), 2.5) == [2 / 3, 0.0]


def test_round_runs_follow_the_components_or_targets_drawn_in_the_box():
    p = problem()
    torch.manual_seed(0)
    heads = {j: ValueNetwork(p.final[j], lam=p.noise.lam, t_final=p.duration, width=8, dtype=F64) for j in p.graph.agents}
    runs, targets = round_runs(p, TEAM, None, NoiseStreams(0), heads, False, 1)
    assert len(runs) == p.n_tasks and torch.equal(targets, p.component_targets) and runs[0].states.shape[:2] == (p.n_steps + 1, 3)
    conditioned = {j: ConditionedValueNetwork(target_family(p.final[j]), lam=p.noise.lam, t_final=p.duration, width=8, dtype=F64)
                   for j in p.graph.agents}  # fmt: skip
    box = ([30.0, 10.0], [40.0, 32.0])
    runs, targets = round_runs(p, TEAM, box, NoiseStreams(0), conditioned, True, 1)
    assert targets.shape == (2, 2) and len(runs) == 2 and runs[0].states.shape[1] == math.ceil(3 / 2)  # episodes per target
    low, high = torch.tensor(box[0], dtype=F64), torch.tensor(box[1], dtype=F64)
    assert bool(((targets >= low) & (targets <= high)).all())
    again, same = round_runs(p, TEAM, box, NoiseStreams(0), conditioned, True, 1)
    assert torch.equal(same, targets) and torch.equal(again[1].states, runs[1].states)  # one stream per round and kind
