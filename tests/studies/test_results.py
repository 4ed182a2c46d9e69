"""Typed results: the dicts results.json holds, and the numbers of a mode from a hand-made team run."""

import math

import pytest
import torch

from torch_lsoc import AgentGraph
from torch_lsoc.continuous import TeamTrajectory
from torch_lsoc.studies import ModeResult, along_track_bound, mode_result

F64 = torch.float64


def trajectory(final_positions):
    """A 1-step, 2-episode, 2-agent team run ending at ``final_positions (E, N, 2)``."""
    end = torch.cat((torch.tensor(final_positions, dtype=F64), torch.zeros(2, 2, 2, dtype=F64)), dim=-1)
    states = torch.stack((torch.zeros_like(end), end))
    nan = torch.full((1, 2, 2), math.nan, dtype=F64)
    return TeamTrajectory(torch.tensor([0.0, 0.1], dtype=F64), states, torch.zeros(1, 2, 2, 2, dtype=F64), {}, nan, nan,
                          AgentGraph(2, [(1, 2)]).subsystems(), torch.zeros(1, 2, 2, 2, dtype=F64))


def test_a_modes_numbers_are_its_terminal_distances():
    traj = trajectory([[[3.0, 4.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 2.0]]])  # targets (0, 0) for both agents
    result = mode_result(traj, torch.zeros(2, 2, dtype=F64), torch.tensor([1.0, 3.0], dtype=F64), 2.0, 2.5, 10,
                         task="component_1", kernel=None)
    assert result.terminal_error == {"1": 2.5, "2": 1.5} and result.terminal_error_max == {"1": 5.0, "2": 2.0}
    assert result.success_rate == 0.5  # episode 1: agent 1 is 5 away; episode 2: both within 2.5
    assert result.total_cost == 2.0 and result.mean_ess is None and result.rollouts_per_s == 5.0 and result.seeds == 2


def test_as_dict_keeps_results_json_order_and_leaves_out_what_a_mode_lacks():
    common = dict(success_rate=1.0, terminal_error={}, terminal_error_max={}, total_cost=0.0, mean_ess=None,
                  rollouts_per_s=None, time_s=1.0, seeds=2)
    component = ModeResult("component_1", None, **common).as_dict()
    assert list(component) == ["task", "kernel", *common]
    offline = ModeResult("new", "balanced", **common, disturbance="fresh", offline_weights="kernel", mixing={"1": {}}).as_dict()
    assert list(offline) == ["task", "kernel", "disturbance", "offline_weights", *common, "mixing"]


def test_the_along_track_bound_is_the_normal_probability_per_agent():
    assert along_track_bound(1.0, 1.96, 1) == pytest.approx(0.95, abs=1e-4)
    assert along_track_bound(2.0, 1.0, 3) == pytest.approx(math.erf(0.5 / math.sqrt(2)) ** 3, rel=1e-15)
    assert along_track_bound(0.0, 1.0, 3) == 1.0
