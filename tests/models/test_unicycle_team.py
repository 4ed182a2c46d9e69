"""The unicycle team's costs against the paper's formulas written out by hand, and its refusals."""

import math
from functools import partial

import pytest
import torch

from torch_lsoc import AgentGraph, kernel_log_weights
from torch_lsoc.continuous import DistanceFinalCost
from torch_lsoc.models import UnicycleTeam

F64 = torch.float64
GRAPH = AgentGraph(3, [(1, 2), (2, 3)])
STARTS = torch.tensor([[10, 10, 0.3, 0], [10, 30, 0.3, 0], [10, 20, 0.3, 0]], dtype=F64)
GOAL = torch.tensor([35.0, 20.0], dtype=F64)
TARGETS = torch.tensor([[35.0, 28.0], [35.0, 14.0]], dtype=F64)


def distance(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1])


def test_running_and_final_costs_are_the_papers_per_subsystem():
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, TARGETS, pairs=[(1, 2)], final_cost=partial(DistanceFinalCost, scale=80.0, bonus=3.0))
    x = STARTS + torch.randn(STARTS.shape, dtype=F64, generator=torch.Generator().manual_seed(0))
    p, p0, g = x[:, :2].tolist(), STARTS[:, :2].tolist(), GOAL.tolist()
    for j, members in GRAPH.subsystems().items():
        expected = 0.9 * (distance(p[j - 1], g) - distance(p0[j - 1], g))
        if j in (1, 2):  # the pair (1, 2) lies inside subsystems 1 and 2 (and 3's members are (2, 3))
            k = 3 - j
            expected += 1.5 * (distance(p[j - 1], p[k - 1]) - distance(p0[j - 1], p0[k - 1]))
        stacked = x[[a - 1 for a in members]].reshape(-1)
        assert team.running[j](stacked).item() == pytest.approx(expected, rel=1e-14, abs=1e-12)
        final = [sum(40.0 * distance(p[a - 1], t) + 3.0 for a in members) for t in TARGETS.tolist()]
        assert team.final[j](stacked).tolist() == pytest.approx(final, rel=1e-14)


def test_offsets_false_drops_the_start_distances_and_other_tasks_reuse_the_final_cost():
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, TARGETS, pairs=[(1, 2)], offsets=False)
    stacked = STARTS.reshape(-1)
    assert team.running[2](stacked).item() == pytest.approx(0.9 * distance((10, 30), (35, 20)) + 1.5 * 20.0, rel=1e-14)
    other = team.final_costs(GOAL[None])[2]
    assert other(stacked).tolist() == pytest.approx([40.0 * sum(distance(s, GOAL.tolist()) for s in STARTS[:, :2].tolist())], rel=1e-14)


def test_kernel_weights_compare_every_members_targets():
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, TARGETS)
    log_w = team.kernel_log_weights(partial(kernel_log_weights, precision=0.5), GOAL)
    for j, members in GRAPH.subsystems().items():
        M = len(members)
        by_hand = kernel_log_weights(TARGETS.repeat(1, M), GOAL.repeat(M), precision=0.5)
        assert torch.equal(log_w[j], by_hand) and log_w[j].shape == (2,)


def test_lists_take_the_starts_dtype_or_torchs_default():
    team = UnicycleTeam.build(GRAPH, STARTS, [35.0, 20.0], [[35.0, 28.0]])
    assert team.goal.dtype == team.component_targets.dtype == F64
    assert UnicycleTeam.build(GRAPH, STARTS.tolist(), [35.0, 20.0], [[35.0, 28.0]]).starts.dtype == torch.get_default_dtype()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"starts": STARTS[:2]}, r"starts must be one finite \(x, y, v, φ\) per agent: \(3, 4\), got \(2, 4\)"),
        ({"goal": torch.zeros(3, dtype=F64)}, r"goal must be one point \(x, y\): shape \(2,\), got \(3,\)"),
        ({"goal": torch.zeros(1, 2, dtype=F64)}, r"goal must be one point \(x, y\): shape \(2,\), got \(1, 2\)"),
        ({"starts": torch.full((3, 4), math.nan, dtype=F64)}, r"starts must be finite, got \[\[nan"),
        ({"component_targets": torch.zeros(0, 2, dtype=F64)}, r"component_targets must be \[\[x, y\], ...\] points"),
        ({"component_targets": torch.tensor([[math.nan, 1.0]], dtype=F64)}, "component_targets must be finite"),
        ({"goal": GOAL.float()}, "goal is torch.float32 on cpu, but starts is torch.float64 on cpu: convert one of them"),
        ({"pairs": [(1, 4)]}, r"pairs must be \[j, k\] of two agents of the graph \(1..3\), got \[\(1, 4\)\]"),
    ],
)
def test_bad_input_is_refused_naming_it(kwargs, message):
    args = {"graph": GRAPH, "starts": STARTS, "goal": GOAL, "component_targets": TARGETS, **kwargs}
    with pytest.raises((ValueError, TypeError), match=message):
        UnicycleTeam.build(**args)


@pytest.mark.parametrize(
    ("new_target", "message"),
    [
        (torch.tensor([35.0, 20.0, 1.0], dtype=F64), r"new_target must be one point \(x, y\): shape \(2,\), got \(3,\)"),
        (torch.tensor([math.nan, 20.0], dtype=F64), r"new_target must be finite, got \[nan, 20.0\]"),
        (torch.tensor([35.0, 20.0]), "new_target is torch.float32 on cpu, but the team's starts is torch.float64"),
    ],
)
def test_a_bad_new_target_is_refused_naming_it(new_target, message):
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, TARGETS)
    with pytest.raises((ValueError, TypeError), match=message):
        team.kernel_log_weights(lambda component_targets, new_target: component_targets[:, 0], new_target)
