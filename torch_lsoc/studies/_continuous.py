"""The paper's continuous examples as a Hydra-free study (docs/continuous_experiment.md).

One run: every component task in closed loop over ``E`` parallel episodes (path-integral
controllers), each episode's component runs recorded; for every kernel the composite computed
online from shared rollouts, and the offline composite driven by the recordings alone (episode
``e`` from episode ``e``'s recordings) under a fresh and under the recorded plant disturbance,
mixing with Theorem 2's weights from the recorded ``log Ẑ`` and with the kernel weights alone;
each component's recordings replayed alone; and the open-loop reference. Learned values add
their modes (:mod:`._learned`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from .._compose import mixing_weights, one_hot_log_weights
from .._graph import AgentGraph
from ..continuous import (
    ComposedFinalCost,
    ComposedPolicy,
    ControlNoise,
    RecordedDesirability,
    TeamRecording,
    TeamTrajectory,
    euler_maruyama_step,
    path_cost,
    run_team,
)
from ..models import UnicycleTeam
from ._results import ModeResult, OpenLoopReference, along_track_bound, mode_result
from ._streams import COMPOSITE, NoiseStreams

# The offline composite runs under a fresh plant disturbance (a new execution) and under the one
# its recordings were made under (the same simulated episode: what open-loop replay can do at best).
OFFLINE_DISTURBANCES = ("fresh", "recorded")
# What the offline composite mixes with: Theorem 2's W_f = softmax(log w̃_f + log Ẑ^f(t)) from the
# recorded log Ẑ (taken along the components' own paths), or the kernel weights w̃ alone, constant
# in time (RecordedDesirability(desirability="equal"): the paper's weight equation read literally).
# results.json's `offline_weights` -> (RecordedDesirability's `desirability`, mode name suffix).
OFFLINE_WEIGHTS = {"recorded_log_z": ("recorded", ""), "kernel": ("equal", "_kernel_weights")}
OPEN_LOOP_EPISODES = 10_000  # Monte Carlo draws of the disturbance for open_loop_reference


@dataclass(frozen=True)
class ContinuousProblem:
    """A validated problem: the team and its costs, the controllers, the kernels and the plant.

    ``controllers``: ``subsystem_controllers`` with its settings bound; ``log_weights {kernel: {j: (F,)}}``;
    ``noise``: one agent's model noise σ and λ (``R = λ(σσᵀ)⁻¹``); ``disturbance (nu,)``: the plant's.
    """

    team: UnicycleTeam
    dynamics: Any
    controllers: Callable[..., dict]
    new_target: Tensor  # (2,)
    log_weights: dict[str, dict[int, Tensor]]
    noise: ControlNoise
    disturbance: Tensor
    dt: float
    n_steps: int
    duration: float  # t_f = n_steps · dt, as configured (not recomputed, so every controller sees the same t_f)

    def __post_init__(self):
        # The path-integral controllers take one σ per channel (build_controllers passes its diagonal).
        if not self.noise.diagonal:
            raise ValueError(f"the study's model noise must be per channel (a diagonal σ, as its path-integral controllers take it), "
                             f"got σ = {self.noise.sigma.tolist()}")

    @property
    def n_tasks(self) -> int:
        return self.team.n_tasks

    @property
    def graph(self) -> AgentGraph:
        return self.team.graph

    @property
    def starts(self) -> Tensor:
        return self.team.starts

    @property
    def component_targets(self) -> Tensor:
        return self.team.component_targets

    @property
    def running(self) -> dict[int, Any]:
        return self.team.running

    @property
    def final(self) -> dict[int, Any]:
        return self.team.final

    def build_controllers(self, generator: torch.Generator | None = None, **kwargs) -> dict:
        """Every subsystem's path-integral controller for the whole episode (``kwargs``: ``task`` or ``log_weights``)."""
        return self.controllers(self.graph, self.dynamics, self.running, self.final, final_time=self.duration,
                                noise_sigma=torch.diagonal(self.noise.sigma), lam=self.noise.lam, generator=generator,
                                **kwargs)  # fmt: skip

    def team_costs(self, traj: TeamTrajectory, final: dict[int, Any], task: int) -> Tensor:
        """``(E,)`` Σ_j [∫ q_j dt + ½ ∫ u_jᵀ R u_j dt + h_j(x_T)], each agent with its own control, task ``task`` of ``final[j]``."""
        total = 0.0
        for j in self.graph.agents:
            cost = path_cost(traj.subsystem_states(j), traj.controls[..., j - 1, :], self.dt, self.running[j],
                             self.noise.control_weight, final[j])  # fmt: skip
            total = total + cost[task]
        return total

    def targets_of(self, task: str) -> Tensor:
        """``(N, 2)`` every agent's target in ``task`` (``component_<f>`` or ``new``)."""
        N = self.graph.n_agents
        if task == "new":
            return self.new_target.expand(N, 2)
        return self.component_targets[int(task.removeprefix("component_")) - 1].expand(N, 2)


def recorded_mixing(models: dict[int, RecordedDesirability], log_w: dict[int, Tensor]) -> dict:
    """What the offline composite mixes: per subsystem ``j`` the weights ``W_f = softmax_f(log w̃_f + log Ẑ^f(t))``
    of its recorded model (``log Ẑ^f = 0`` for ``desirability="equal"``: the kernel weights), averaged
    over steps and seeds, and how often per episode the dominant component changes from one step to the next."""
    out = {}
    for j, model in models.items():
        W = mixing_weights(model.log_z, log_w[j])  # (F, n, E)
        dominant = W.argmax(0)
        out[str(j)] = {
            "mean_weights": W.mean((1, 2)).tolist(),
            "dominant_switches_per_episode": (dominant[1:] != dominant[:-1]).double().sum(0).mean().item(),
        }
    return out


def open_loop_reference(problem: ContinuousProblem, targets: Tensor, radius: float, episodes: int, streams: NoiseStreams) -> OpenLoopReference:
    """What time-indexed (open-loop) replay can reach under the plant's disturbance, whatever its controls.

    ``straight_line_success``: each agent flies the straight line to its target ``targets (N, 2)``
    at the constant speed that ends there at ``t_f`` without disturbance (no control at all);
    ``episodes`` Monte Carlo draws of the disturbance. ``along_track_sd``: the s.d. of the position
    error a speed disturbance ``σ w(t)`` leaves along a straight track, ``σ t_f^{3/2}/√3``, the
    same for every plan; ``along_track_bound``: the chance that all ``N`` agents' along-track
    errors alone stay inside ``radius`` (an upper bound on straight-path replay success).
    """
    duration, start = problem.duration, problem.starts[:, :2]
    offset = targets - start
    heading = torch.atan2(offset[:, 1], offset[:, 0])
    x = torch.cat((start, (offset.norm(dim=-1) / duration)[:, None], heading[:, None]), dim=-1).expand(episodes, -1, -1)
    noise = torch.randn((problem.n_steps, *x.shape[:-1], problem.dynamics.nu), generator=streams.generator("open_loop"),
                        dtype=x.dtype, device=x.device)  # fmt: skip
    push = noise * problem.disturbance / math.sqrt(problem.dt)
    for n in range(problem.n_steps):
        x = euler_maruyama_step(problem.dynamics, x, n * problem.dt, push[n], problem.dt)
    sd = problem.disturbance[0].item() * duration**1.5 / math.sqrt(3)
    return OpenLoopReference(
        straight_line_success=((x[..., :2] - targets).norm(dim=-1) < radius).all(-1).double().mean().item(),
        along_track_sd=sd, along_track_bound=along_track_bound(sd, radius, problem.graph.n_agents), episodes=episodes,
    )  # fmt: skip


def shared_plant_noise(recordings: list[TeamRecording]) -> Tensor:
    """The plant disturbance all ``recordings`` were made under (the component runs of one seed share it)."""
    noise = recordings[0].plant_noise
    if noise is None or any(r.plant_noise is None or not torch.equal(r.plant_noise, noise) for r in recordings):
        raise ValueError("the component recordings were not made under one recorded plant disturbance")
    return noise


@dataclass
class ModeRuns:
    """What a study's modes give so far: their results, team runs and every agent's targets."""

    modes: dict[str, ModeResult] = field(default_factory=dict)
    trajectories: dict[str, TeamTrajectory] = field(default_factory=dict)
    targets: dict[str, Tensor] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, traj: TeamTrajectory, result: ModeResult, targets: Tensor, seconds: float) -> None:
        self.modes[name], self.trajectories[name], self.targets[name] = result, traj, targets
        self.timings[f"{name}_s"] = seconds

    def update(self, other: ModeRuns) -> None:
        """Every mode of ``other`` added after these."""
        for part in ("modes", "trajectories", "targets", "timings"):
            getattr(self, part).update(getattr(other, part))


def sampled_modes(
    problem: ContinuousProblem, episodes: int, radius: float, streams: NoiseStreams, fresh: Tensor, recordings_dir: Path,
    *, progress: bool = True,
) -> ModeRuns:  # fmt: skip
    """The path-integral modes: components (recorded under ``recordings_dir``), online composites,
    offline composites from the saved recordings (``fresh (n, E, N, nu)``: the fresh plant noise)
    and the components' replays. Each recording's metadata names ``streams.seed``."""
    E, N = episodes, problem.graph.n_agents
    K = getattr(problem.controllers, "keywords", {}).get("n_rollouts")  # rollouts per second only where known
    x0 = problem.starts.expand(E, N, problem.starts.shape[-1]).clone()
    rollouts = None if K is None else problem.n_steps * E * K * len(problem.graph.subsystems())
    runs = ModeRuns()
    plant_noise: dict[str, Tensor] = {"fresh": fresh}

    def sampled(controller_index: int, **kwargs) -> tuple[TeamTrajectory, float]:
        controllers = problem.build_controllers(streams.generator("controller", controller_index), **kwargs)
        start = time.perf_counter()
        traj = run_team(problem.graph, problem.dynamics, controllers, x0, dt=problem.dt, n_steps=problem.n_steps,
                        disturbance=problem.disturbance, generator=streams.generator("plant"))  # fmt: skip
        return traj, time.perf_counter() - start

    def offline(models: dict[int, RecordedDesirability], log_w: dict[int, Tensor], disturbance: str) -> tuple[TeamTrajectory, float]:
        """Episode ``e`` driven by episode ``e``'s saved component recordings alone, mixed with ``log_w``; all episodes in one run."""
        start = time.perf_counter()
        policies = {j: ComposedPolicy(models[j], log_w[j]) for j in problem.graph.agents}
        traj = run_team(problem.graph, problem.dynamics, policies, x0, dt=problem.dt, n_steps=problem.n_steps,
                        disturbance=problem.disturbance, plant_noise=plant_noise[disturbance])  # fmt: skip
        return traj, time.perf_counter() - start

    n_modes = problem.n_tasks * 2 + len(problem.log_weights) * (1 + len(OFFLINE_WEIGHTS) * len(OFFLINE_DISTURBANCES))
    bar = tqdm(total=n_modes, desc="modes", disable=not progress, file=sys.stderr)
    recordings_dir.mkdir(parents=True, exist_ok=True)
    for f in range(problem.n_tasks):
        name = f"component_{f + 1}"
        bar.set_postfix(mode=name)
        traj, seconds = sampled(f, task=f)
        targets = problem.targets_of(name)
        runs.add(name, traj, mode_result(traj, targets, problem.team_costs(traj, problem.final, f), seconds, radius, rollouts,
                                         task=name, kernel=None), targets, seconds)  # fmt: skip
        for e in range(E):
            traj.recording(episode=e, task=name, seed=streams.seed, episode_index=e).save(recordings_dir / f"{name}_episode{e}.pt")
        bar.update()
    # The offline modes read the saved recordings back (episode e's drive episode e, stacked into one run).
    recordings = [
        TeamRecording.stack([TeamRecording.load(recordings_dir / f"component_{f + 1}_episode{e}.pt", map_location=problem.starts.device)
                             for e in range(E)])
        for f in range(problem.n_tasks)
    ]  # fmt: skip
    models = {desirability: {j: RecordedDesirability(recordings, j, desirability=desirability) for j in problem.graph.agents}
              for desirability, _ in OFFLINE_WEIGHTS.values()}  # fmt: skip
    plant_noise["recorded"] = shared_plant_noise(recordings)
    new_targets = problem.targets_of("new")
    for kernel, log_w in problem.log_weights.items():
        composed = {j: ComposedFinalCost(problem.final[j], log_w[j], problem.noise.lam) for j in problem.graph.agents}
        name = f"online_composite_{kernel}"
        bar.set_postfix(mode=name)
        traj, seconds = sampled(COMPOSITE, log_weights=log_w)
        runs.add(name, traj, mode_result(traj, new_targets, problem.team_costs(traj, composed, 0), seconds, radius, rollouts,
                                         task="new", kernel=kernel), new_targets, seconds)  # fmt: skip
        bar.update()
        for weights, (desirability, suffix) in OFFLINE_WEIGHTS.items():
            mixing = recorded_mixing(models[desirability], log_w)
            for disturbance in OFFLINE_DISTURBANCES:
                name = f"offline_composite_{kernel}{suffix}" + ("" if disturbance == "fresh" else f"_{disturbance}_disturbance")
                bar.set_postfix(mode=name)
                traj, seconds = offline(models[desirability], log_w, disturbance)
                result = mode_result(traj, new_targets, problem.team_costs(traj, composed, 0), seconds, radius, None, task="new",
                                     kernel=kernel, disturbance=disturbance, offline_weights=weights, mixing=mixing)  # fmt: skip
                runs.add(name, traj, result, new_targets, seconds)
                bar.update()
    for f in range(problem.n_tasks):
        name = f"replay_component_{f + 1}"
        bar.set_postfix(mode=name)
        only = one_hot_log_weights(problem.n_tasks, f, problem.starts)
        traj, seconds = offline(models["recorded"], {j: only for j in problem.graph.agents}, "fresh")
        targets = problem.targets_of(f"component_{f + 1}")
        result = mode_result(traj, targets, problem.team_costs(traj, problem.final, f), seconds, radius, None,
                             task=f"component_{f + 1}", kernel=None, disturbance="fresh")  # fmt: skip
        runs.add(name, traj, result, targets, seconds)
        bar.update()
    bar.close()
    return runs
