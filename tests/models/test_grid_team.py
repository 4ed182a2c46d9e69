"""The grid team's joint pieces against per-state loops written out by hand, and its refusals."""

import itertools
import math

import pytest
import torch

from torch_lsoc import AgentGraph
from torch_lsoc.models import GridObstacleCost, GridPairDistanceCost, GridTeam, GridWorld, TargetKernel

F64 = torch.float64
GRID = GridWorld(3, 3, obstacles=[(2, 2)])
GRAPH = AgentGraph(3, [(1, 2), (2, 3)])
GOALS = {1: [(1, 1), (3, 3)], 2: [(1, 1), (3, 3)], 3: [(1, 3)]}
COSTS = {1: [GridPairDistanceCost(2.0, (1, 2)), GridObstacleCost(1.0, obstacle=5.0, free=0.5)], 2: [GridObstacleCost()], 3: []}


def cells():
    return [(r, c) for r in range(1, 4) for c in range(1, 4)]  # GridWorld's row-major cell order


def test_running_cost_boundary_and_final_cost_per_joint_state():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    sub = team.subsystems[1]
    assert sub.members == (1, 2) and sub.q.shape == (9, 9) and sub.boundary.shape == (9, 9)
    h = team.final_cost(1, {1: (3, 3), 2: (1, 1), 3: (1, 3)}, kappa=10.0)
    for (i, a), (j, b) in itertools.product(enumerate(cells()), repeat=2):
        o = [5.0 if cell == (2, 2) else 0.5 for cell in (a, b)]
        assert sub.q[i, j].item() == pytest.approx(2.0 * (abs(a[0] - b[0]) + abs(a[1] - b[1])) + o[0] * o[1], rel=1e-15)
        assert bool(sub.boundary[i, j]) == (a in GOALS[1] and b in GOALS[2])
        assert h[i, j].item() == pytest.approx(10.0 * (abs(a[0] - 3) + abs(a[1] - 3) + abs(b[0] - 1) + abs(b[1] - 1)), rel=1e-15)
    assert not bool(team.subsystems[3].q.any())  # no cost terms: q = 0


def test_target_kernel_is_the_gaussian_of_the_stacked_targets():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    components = [{1: (1, 1), 2: (1, 1), 3: (1, 3)}, {1: (3, 3), 2: (3, 3), 3: (1, 3)}]
    new = {1: (1, 1), 2: (3, 3), 3: (1, 3)}
    log_w = TargetKernel([1.0, 4.0]).log_weights(team, 2, components, new)
    assert team.stacked_target(2, new).tolist() == [1, 1, 3, 3, 1, 3]
    # members (1, 2, 3): component 1 differs from new in agent 2 by (2, 2), component 2 in agent 1 by (2, 2)
    raw = [math.exp(-0.5 * (4 * 1.0 + 4 * 4.0))] * 2
    assert log_w.exp().tolist() == pytest.approx([w / sum(raw) for w in raw], rel=1e-14)


@pytest.mark.parametrize(
    ("goals", "costs", "message"),
    [
        ({1: [(1, 1)], 2: [(1, 1)]}, COSTS, r"goal cells must be given for agents \[1, 2, 3\]: missing \[3\]"),
        (GOALS, {**COSTS, 4: []}, r"running costs must be given for agents \[1, 2, 3\]: missing \[\], unknown \[4\]"),
        ({**GOALS, 3: [(4, 1)]}, COSTS, "goal cell of agent 3"),
        ({1.5: [(1, 1)], 2: [(1, 1)], 3: [(1, 3)]}, COSTS, "goal cells name agent 1.5, but agent ids are integers"),
        (GOALS, {1: [], 2: [], "3": []}, "running costs name agent .3., but agent ids are integers"),
    ],
)
def test_bad_teams_are_refused(goals, costs, message):
    with pytest.raises(ValueError, match=message):
        GridTeam(GRID, GRAPH, goals, costs, dtype=F64)


def test_targets_off_the_goal_cells_are_refused():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    with pytest.raises(ValueError, match=r"targets: \[1, 2\] is not a goal cell of agent 1"):
        team.final_cost(1, {1: (1, 2), 2: (1, 1), 3: (1, 3)}, kappa=1.0)
    with pytest.raises(ValueError, match=r"targets name agent '3', but agent ids are integers"):
        team.final_cost(1, {1: (1, 1), 2: (1, 1), "3": (1, 3)}, kappa=1.0)
    with pytest.raises(ValueError, match="GridPairDistanceCost names agent 2.5"):
        GridPairDistanceCost(1.0, (1, 2.5))


def test_without_a_dtype_the_team_is_in_torchs_default():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS)
    assert team.subsystems[1].q.dtype == torch.get_default_dtype() == GRID.wind().dtype
    assert team.subsystems[1].passive.dtype == torch.get_default_dtype()


def test_kappa_below_the_least_step_cost_is_named_per_subsystem():
    grid = GridWorld(3, 3)
    team = GridTeam(grid, AgentGraph(2, [(1, 2)]), {1: [(1, 1)], 2: [(3, 3)]}, {1: [GridObstacleCost(free=2.0)], 2: [GridObstacleCost(free=3.0)]},
                    dtype=F64)  # fmt: skip
    # Interior running costs: 2·2 = 4 (subsystem 1, both members free) and 3·3 = 9 (subsystem 2).
    assert team.kappa_below_step_cost(10.0) == {}
    assert team.kappa_below_step_cost(5.0) == {2: 9.0}
    assert team.kappa_below_step_cost(4.0) == {1: 4.0, 2: 9.0}


def test_the_largest_solve_is_the_biggest_subsystems_lower_bound():
    grid, graph = GridWorld(5, 5), AgentGraph(3, [(1, 2), (2, 3)])
    size = GridTeam.largest_solve(grid, graph, {1: [(1, 1)], 2: [(1, 1), (5, 5)], 3: [(5, 5)]}, 2, F64)
    # Subsystem 2 holds all three agents: 25³ joint states, a basis of 1·2·1 boundary tasks.
    assert (size.central, size.members, size.joint, size.n_boundary) == (2, (1, 2, 3), 25**3, 2)
    # The documented lower bound: 4 joint tensors per basis task and 5 per component task.
    assert size.bytes == 25**3 * 8 * (4 * 2 + 5 * 2)
    assert GridTeam.largest_solve(grid, graph, {}, 2, torch.float32).bytes == 25**3 * 4 * (4 * 1 + 5 * 2)


def test_target_kernel_refuses_targets_final_cost_refuses():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    components = [{1: (1, 1), 2: (1, 1), 3: (1, 3)}, {1: (3, 3), 2: (3, 3), 3: (1, 3)}]
    kernel = TargetKernel(1.0)
    with pytest.raises(ValueError, match=r"target of agent 1 \[9, 9\] is outside the 3×3 grid"):
        kernel.log_weights(team, 1, components, {1: (9, 9), 2: (3, 3), 3: (1, 3)})
    with pytest.raises(ValueError, match=r"components\[1\]: \[2, 2\] is not a goal cell of agent 2"):
        kernel.log_weights(team, 1, [components[0], {**components[1], 2: (2, 2)}], components[0])
    with pytest.raises(ValueError, match=r"new must name agents \[1, 2, 3\], got \[1, 2\]"):
        kernel.log_weights(team, 1, components, {1: (1, 1), 2: (3, 3)})
    with pytest.raises(ValueError, match="give at least one component task"):
        kernel.log_weights(team, 1, [], components[0])


def test_an_obstacle_on_a_goal_cell_is_refused():
    with pytest.raises(ValueError, match=r"goal cell \[2, 2\] of agent 2 is an obstacle"):
        GridTeam(GRID, GRAPH, {**GOALS, 2: [(1, 1), (2, 2)]}, COSTS, dtype=F64)


@pytest.mark.parametrize("kappa", [math.nan, math.inf, -1.0, 0.0])
def test_kappa_that_is_not_finite_and_positive_is_refused(kappa):
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    with pytest.raises(ValueError, match="kappa must be finite and positive"):
        team.final_cost(1, {1: (3, 3), 2: (1, 1), 3: (1, 3)}, kappa)
