"""The continuous study's modes that use learned values only: no rollouts at run time.

- ``learned_component_<f>``: component ``f``'s learned head in closed loop;
- ``learned_composite_<kernel>``: Theorem 2 on the learned heads, ``W_f = softmax_f(log w̃_f + log Z_θ^f(x̄, t))``;
- ``learned_blend_<kernel>``: the constant kernel-weight blend ``Σ_f w̃_f u^f(x̄, t)`` of the learned feedback controls;
- ``learned_conditioned``: the target-conditioned value at the new target, with no further training,
  and its success over a grid of targets in the box it was trained over.

Every mode runs the episodes in parallel under the given (fresh) plant noise.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import Tensor

from .._compose import one_hot_log_weights
from ..continuous import BlendedPolicy, ComposedFinalCost, ComposedPolicy, run_team
from ..continuous.learned import LearnedDesirability, subsystem_models
from ._continuous import ContinuousProblem, ModeRuns
from ._results import mode_result

GRID = (4, 5)  # targets (columns in x, rows in y) of the conditioned grid


def learned_modes(
    problem: ContinuousProblem, episodes: int, radius: float, plant_noise: Tensor, networks: dict[int, Any],
    conditioned: dict[int, Any] | None = None, box: tuple[list[float], list[float]] | None = None,
) -> tuple[ModeRuns, dict | None]:  # fmt: skip
    """The learned modes and, with ``conditioned`` networks, their grid over ``box = (low, high)``
    (``{"x", "y", "success_rate"}``); ``plant_noise (n, E, N, nu)``."""
    graph, N = problem.graph, problem.graph.n_agents
    x0 = problem.starts.expand(episodes, N, problem.starts.shape[-1]).clone()
    models = subsystem_models(graph, problem.dynamics, problem.noise)
    learned = {j: LearnedDesirability(networks[j], *models[j]) for j in graph.agents}
    runs = ModeRuns()

    def team_run(policies: dict) -> tuple[Any, float]:
        start = time.perf_counter()
        traj = run_team(graph, problem.dynamics, policies, x0, dt=problem.dt, n_steps=problem.n_steps,
                        disturbance=problem.disturbance, plant_noise=plant_noise)  # fmt: skip
        return traj, time.perf_counter() - start

    def closed_loop(name: str, policies: dict, task: str, kernel: str | None, final: dict, index: int) -> None:
        traj, seconds = team_run(policies)
        targets = problem.targets_of(task)
        result = mode_result(traj, targets, problem.team_costs(traj, final, index), seconds, radius, None, task=task,
                             kernel=kernel, disturbance="fresh")  # fmt: skip
        runs.add(name, traj, result, targets, seconds)

    for f in range(problem.n_tasks):
        only = one_hot_log_weights(problem.n_tasks, f, problem.starts)
        closed_loop(f"learned_component_{f + 1}", {j: ComposedPolicy(learned[j], only) for j in graph.agents},
                    f"component_{f + 1}", None, problem.final, f)  # fmt: skip
    for kernel, log_w in problem.log_weights.items():
        composed = {j: ComposedFinalCost(problem.final[j], log_w[j], problem.noise.lam) for j in graph.agents}
        for mode, policy in (("composite", ComposedPolicy), ("blend", BlendedPolicy)):
            closed_loop(f"learned_{mode}_{kernel}", {j: policy(learned[j], log_w[j]) for j in graph.agents}, "new", kernel,
                        composed, 0)  # fmt: skip
    if conditioned is None:
        return runs, None

    def conditioned_policies(target: Tensor) -> dict:
        out = {}
        for j, members in graph.subsystems().items():
            task = conditioned[j].tasks(target.repeat(len(members)).unsqueeze(0))
            out[j] = ComposedPolicy(LearnedDesirability(task, *models[j]), torch.zeros(1, dtype=target.dtype, device=target.device))
        return out

    new_final = {j: conditioned[j].final_cost.tasks(problem.new_target.repeat(len(m)).unsqueeze(0))
                 for j, m in graph.subsystems().items()}  # fmt: skip
    closed_loop("learned_conditioned", conditioned_policies(problem.new_target), "new", None, new_final, 0)
    low, high = box
    xs = torch.linspace(low[0], high[0], GRID[0], dtype=x0.dtype, device=x0.device)
    ys = torch.linspace(low[1], high[1], GRID[1], dtype=x0.dtype, device=x0.device)
    success = []
    for y in ys:
        row = []
        for x in xs:
            target = torch.stack((x, y))
            traj, _ = team_run(conditioned_policies(target))
            error = torch.linalg.vector_norm(traj.states[-1, ..., :2] - target, dim=-1)
            row.append((error < radius).all(-1).double().mean().item())
        success.append(row)
    return runs, {"x": xs.tolist(), "y": ys.tolist(), "success_rate": success}
