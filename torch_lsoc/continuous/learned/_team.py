"""Learned values in the team's own closed loop: the states decentralised execution reaches.

Each subsystem's value is trained on the subsystem's own model, in which every member follows the
subsystem's control. In the team each member follows its own subsystem's value instead, so the
members of a subsystem reach joint states that training never visited (on the paper's Example 2
an agent turned to a heading of −3.1 rad and drove backwards, outside the training box). These
functions run the team under the learned values and give each subsystem's joint states along
those runs, to train on further (:class:`~._training.ValueTrainer` with ``normalised=True``), in
rounds: train, run the team, add its states, train again.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from ..._compose import one_hot_log_weights
from ..._graph import AgentGraph
from .._closed_loop import TeamTrajectory, run_team
from .._dynamics import ControlAffineSDE
from .._mpc import ComposedPolicy
from .._noise import ControlNoise
from .._team import TeamDynamics
from ._model import LearnedDesirability
from ._sampling import TrajectoryStarts


def subsystem_models(graph: AgentGraph, dynamics: ControlAffineSDE, noise: ControlNoise) -> dict[int, tuple[TeamDynamics, ControlNoise]]:
    """``{central j: (joint dynamics, joint model noise)}``: one agent's model stacked over subsystem ``j``.

    ``noise`` is one agent's ``(nu_a, nu_a)`` σ (every member's is the same, the members' noises are
    independent): subsystem ``j``'s σ is the block diagonal of its members' σ, ``R`` that of theirs.
    """
    if noise.nu != dynamics.nu:
        raise ValueError(f"noise must be one agent's model noise (nu = {dynamics.nu}, the agent dynamics' nu), got nu = {noise.nu}: "
                         "a team's joint noise is the block diagonal of its agents' σ, built here")
    return {j: (TeamDynamics.replicate(dynamics, len(m)), ControlNoise(torch.block_diag(*[noise.sigma] * len(m)), noise.lam))
            for j, m in graph.subsystems().items()}  # fmt: skip


def component_team_runs(graph: AgentGraph, agent_dynamics: ControlAffineSDE, values: Mapping[int, LearnedDesirability], x0: Tensor, *,
                        dt: float, n_steps: int, disturbance, generator: torch.Generator | None = None) -> list[TeamTrajectory]:
    """One closed-loop team run per task ``f``, every subsystem ``j`` following task ``f`` of ``values[j]``.

    Args:
        values: ``{agent j: its subsystem's learned model}``, every one with the same ``F`` tasks.
        x0: ``(N, nx_a)`` or ``(E, N, nx_a)`` start states; the other arguments as for :func:`~.._closed_loop.run_team`
            (``generator``: the plant noise, drawn for task 1's run first, then task 2's, …).
    """
    if set(values) != set(graph.agents):
        raise ValueError(f"values must give one learned model per agent {sorted(graph.agents)}, got {sorted(values)}")
    n_tasks = {v.n_tasks for v in values.values()}
    if len(n_tasks) != 1:
        raise ValueError(f"every subsystem's learned model must have the same number of tasks, got {sorted(n_tasks)}")
    (F,) = n_tasks
    runs = []
    for f in range(F):
        policies = {j: ComposedPolicy(values[j], one_hot_log_weights(F, f, x0)) for j in graph.agents}
        runs.append(run_team(graph, agent_dynamics, policies, x0, dt=dt, n_steps=n_steps, disturbance=disturbance, generator=generator))
    return runs


def team_starts(runs: Sequence[TeamTrajectory], agent: int, std=0.0) -> TrajectoryStarts:
    """Training starts at agent ``agent``'s subsystem's joint states along ``runs`` (every episode of
    each, on one time grid), perturbed by ``std`` per coordinate."""
    if not runs:
        raise ValueError("runs must hold at least one team run")
    times = runs[0].times
    for run in runs[1:]:
        if run.times.shape != times.shape or not torch.equal(run.times, times):
            raise ValueError("runs must share one time grid")
    states = [run.subsystem_states(agent) for run in runs]
    states = [s if s.ndim == 3 else s.unsqueeze(1) for s in states]  # (T+1, E, nx_j)
    return TrajectoryStarts(torch.cat(states, dim=1), times, std)
