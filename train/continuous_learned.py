"""train/continuous.py's modes that use learned values only: no rollouts at run time.

- ``learned_component_<f>``: component ``f``'s learned head in closed loop;
- ``learned_composite_<kernel>``: Theorem 2 on the learned heads, ``W_f = softmax_f(log w̃_f + log Z_θ^f(x̄, t))``;
- ``learned_blend_<kernel>``: the constant kernel-weight blend ``Σ_f w̃_f u^f(x̄, t)`` of the learned feedback controls;
- ``learned_conditioned``: the target-conditioned value at the new target, with no further training
  (where the learned run trained one), and its success over a grid of targets in the box it was
  trained over (``learned_conditioned_grid`` in results.json and a figure).

Every mode runs the configured seeds as parallel episodes under a fresh plant disturbance.
"""

from __future__ import annotations

import time

import torch
from common.learned import subsystem_models
from common.streams import one_hot_log_weights
from torch import Tensor

from torch_lsoc.continuous import BlendedPolicy, ComposedFinalCost, ComposedPolicy, run_team
from torch_lsoc.continuous.learned import LearnedDesirability

GRID = (4, 5)  # targets (columns in x, rows in y) of the conditioned grid


def learned_modes(exp, cfg, networks: dict, conditioned: dict | None, box, x0: Tensor, plant_noise: Tensor, summarise) -> tuple[dict, dict, dict, dict | None]:
    """``(modes, trajectories, targets_of, grid)``; ``box``: the conditioned networks' training box of
    targets ``(low, high)``; ``summarise(traj, targets (N, 2), final costs, task, seconds)`` gives a
    mode's numbers (the experiment's own episode cost accounting)."""
    N = exp.graph.n_agents
    models = subsystem_models(exp.graph, exp.dynamics, exp.noise)
    learned = {j: LearnedDesirability(networks[j], *models[j]) for j in exp.graph.agents}
    modes, trajectories, targets_of = {}, {}, {}

    def closed_loop(name: str, policies: dict, targets: Tensor, final: dict, task: int, extra: dict) -> None:
        start = time.perf_counter()
        traj = run_team(exp.graph, exp.dynamics, policies, x0, dt=exp.dt, n_steps=exp.n_steps, disturbance=exp.disturbance,
                        plant_noise=plant_noise)
        seconds = time.perf_counter() - start
        trajectories[name], targets_of[name] = traj, targets
        modes[name] = {**extra, "disturbance": "fresh", **summarise(traj, targets, final, task, seconds)}

    for f in range(exp.n_tasks):
        only = one_hot_log_weights(exp.n_tasks, f, exp.starts)
        closed_loop(f"learned_component_{f + 1}", {j: ComposedPolicy(learned[j], only) for j in exp.graph.agents},
                    exp.component_targets[f].expand(N, 2), exp.final, f, {"task": f"component_{f + 1}", "kernel": None})
    new_targets = exp.new_target.expand(N, 2)
    for kernel, log_w in exp.log_weights.items():
        composed = {j: ComposedFinalCost(exp.final[j], log_w[j], exp.noise.lam) for j in exp.graph.agents}
        for mode, policy in (("composite", ComposedPolicy), ("blend", BlendedPolicy)):
            closed_loop(f"learned_{mode}_{kernel}", {j: policy(learned[j], log_w[j]) for j in exp.graph.agents}, new_targets,
                        composed, 0, {"task": "new", "kernel": kernel})
    grid = None
    if conditioned is not None:
        def conditioned_policies(target: Tensor) -> dict:
            out = {}
            for j, members in exp.graph.subsystems().items():
                task = conditioned[j].tasks(target.repeat(len(members)).unsqueeze(0))
                out[j] = ComposedPolicy(LearnedDesirability(task, *models[j]), torch.zeros(1, dtype=target.dtype, device=target.device))
            return out

        new_final = {j: conditioned[j].final_cost.tasks(exp.new_target.repeat(len(m)).unsqueeze(0))
                     for j, m in exp.graph.subsystems().items()}
        closed_loop("learned_conditioned", conditioned_policies(exp.new_target), new_targets, new_final, 0,
                    {"task": "new", "kernel": None})
        grid = conditioned_grid(exp, cfg, box, conditioned_policies, x0, plant_noise)
    return modes, trajectories, targets_of, grid


def conditioned_grid(exp, cfg, box, policies_for, x0: Tensor, plant_noise: Tensor) -> dict:
    """Success of the target-conditioned value at a grid of targets inside its training box ``(low, high)``."""
    low, high = box
    xs = torch.linspace(low[0], high[0], GRID[0], dtype=x0.dtype, device=x0.device)
    ys = torch.linspace(low[1], high[1], GRID[1], dtype=x0.dtype, device=x0.device)
    success = []
    for y in ys:
        row = []
        for x in xs:
            target = torch.stack((x, y))
            traj = run_team(exp.graph, exp.dynamics, policies_for(target), x0, dt=exp.dt, n_steps=exp.n_steps,
                            disturbance=exp.disturbance, plant_noise=plant_noise)
            error = torch.linalg.vector_norm(traj.states[-1, ..., :2] - target, dim=-1)
            row.append((error < cfg.radius).all(-1).double().mean().item())
        success.append(row)
    return {"x": xs.tolist(), "y": ys.tolist(), "success_rate": success}
