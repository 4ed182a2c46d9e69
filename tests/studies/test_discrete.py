"""The discrete study on a small grid team: Theorem 1 exact, the basis exact, saved components compose alike."""

from functools import partial

import pytest
import torch

from torch_lsoc import AgentGraph
from torch_lsoc.discrete import solve
from torch_lsoc.models import GridObstacleCost, GridPairDistanceCost, GridTeam, GridWorld, TargetKernel
from torch_lsoc.studies import DiscreteProblem, StudyHooks, discrete_study

F64 = torch.float64
GRID = GridWorld(4, 4, obstacles=[(2, 3)])
GRAPH = AgentGraph(2, [(1, 2)])
GOALS = {1: [(1, 1), (4, 4), (1, 4)], 2: [(1, 1), (4, 4), (1, 4)]}
COSTS = {1: [GridPairDistanceCost(1.0, (1, 2)), GridObstacleCost()], 2: [GridObstacleCost()]}


def problem():
    team = GridTeam(GRID, GRAPH, GOALS, COSTS, dtype=F64)
    components = [{1: (1, 1), 2: (1, 1)}, {1: (4, 4), 2: (4, 4)}]
    return DiscreteProblem(team, {1: (4, 1), 2: (3, 1)}, components, {1: (1, 4), 2: (1, 4)}, 20.0, 1.0, TargetKernel(0.5),
                           partial(solve, tol=1e-13))


class Recorder(StudyHooks):
    def __init__(self):
        self.phases, self.evaluated_subsystems = set(), []

    def solved(self, phase, central, solution):
        assert solution.converged
        self.phases.add(phase)

    def evaluated(self, central, value):
        self.evaluated_subsystems.append(central)


def run(saved=None, hooks=None):
    return discrete_study(problem(), episodes=50, max_steps=30, generator=torch.Generator().manual_seed(0), saved=saved,
                          hooks=hooks, progress=False)


def test_the_composite_is_exact_the_basis_is_exact_and_the_optimum_is_optimal():
    hooks = Recorder()
    result = run(hooks=hooks)
    assert hooks.phases == {"components", "boundary basis", "resolve new", "direct composed"}
    assert sorted(hooks.evaluated_subsystems) == [1, 2]
    for r in result.subsystems.values():
        # Theorem 1: the kernel composite solves the composed final cost; both are solves to 1e-13 relative.
        assert r.composite_vs_direct_max_abs < 1e-9
        assert r.basis_vs_resolved_max_abs < 1e-9  # the basis composes the new final cost exactly
        assert r.gap >= -1e-9  # nothing beats the optimum of the new task
        assert sum(r.weights) == pytest.approx(1.0, rel=1e-12)
    assert set(result.episodes) == {"component_1", "component_2", "kernel_composite", "basis_composite", "resolved_new"}
    assert result.episodes["resolved_new"].as_dict().keys() == {"success_rate", "mean_steps", "mean_cost", "terminal_cells"}


def test_saved_components_compose_to_the_same_numbers_without_solving():
    solved = run()
    saved = ({j: s.log_z for j, s in solved.solved.items()}, {j: s.log_z for j, s in solved.solved_basis.items()})
    hooks = Recorder()
    again = run(saved=saved, hooks=hooks)
    assert hooks.phases == set() and again.solved is None  # nothing was solved
    for j, r in again.subsystems.items():
        first = solved.subsystems[j]
        assert r.logz_start_composite == first.logz_start_composite and r.weights == first.weights
        assert r.V_start_new_optimal == pytest.approx(first.V_start_new_optimal, abs=1e-9)  # basis composite vs re-solve
        assert r.basis_vs_resolved_max_abs is None
    assert "resolved_new" not in again.episodes
    assert again.episodes["kernel_composite"] == solved.episodes["kernel_composite"]  # the same draws, the same policy
