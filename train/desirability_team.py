"""train/desirability.py's rounds on the team's own closed loop (``learned.team``).

Each subsystem's network is first trained on its own model, in which every member follows that
network. In the team each agent follows its own subsystem's network, so a subsystem's members
reach joint states its training never saw. Each round runs the team under the learned values
(every agent on its own subsystem's network; ``episodes`` runs of every component task, or of
``targets`` targets drawn from the conditioned box, from the episode's start under the plant
disturbance) and trains every network further, from where the last round left it, with its
normalisation kept, on the joint states of all rounds' team runs so far (dataset aggregation):
``steps`` path-loss steps from those states (perturbed by ``noise``; a ``share`` of the starts,
the rest from ``learned.starts``), then ``relative_entropy_steps`` closed-loop steps from them
(perturbed by ``closed_loop_noise``), both at ``lr``. Each round's team success (every agent within
``radius`` of its target at the end) is recorded before the round trains, and once more after the last.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import torch
from common.config import ConfigError
from common.learned import member_pattern
from torch import Tensor

from torch_lsoc.continuous import TeamTrajectory
from torch_lsoc.continuous.learned import LearnedDesirability, MixedStarts, TrainingConfig, component_team_runs, team_starts
from torch_lsoc.studies import NoiseStreams, subsystem_models


def team_training(training: TrainingConfig, team, team_round: int) -> TrainingConfig:
    """The training configuration of round ``team_round``: the first one's, with the round's steps,
    learning rate and its own random stream."""
    return dataclasses.replace(training, steps=team.steps, relative_entropy_steps=team.relative_entropy_steps, lr=team.lr,
                               relative_entropy_lr=team.lr, seed=training.seed + 1000 * team_round)


def check_team(team, nx: int) -> None:
    """Clear errors for a bad ``learned.team`` (``nx``: one agent's state size) before any training."""
    for key in ("rounds", "episodes", "targets", "steps", "relative_entropy_steps"):
        value = team[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key in ("rounds", "relative_entropy_steps") else 1):
            raise ConfigError(f"learned.team.{key} must be a {'non-negative' if key in ('rounds', 'relative_entropy_steps') else 'positive'} "
                              f"integer, got {value!r}")
    if not team.lr > 0:
        raise ConfigError(f"learned.team.lr must be positive, got {team.lr}")
    if not 0 < team.share <= 1:
        raise ConfigError(f"learned.team.share must be in (0, 1], got {team.share}")
    for key in ("noise", "closed_loop_noise"):
        if len(team[key]) != nx or any(not v >= 0 for v in team[key]):
            raise ConfigError(f"learned.team.{key} must give one s.d. >= 0 per agent state coordinate ({nx}), got {list(team[key])}")


def team_values(exp, networks: dict, conditioned: bool, targets: Tensor) -> dict[int, LearnedDesirability]:
    """``{j: learned model}``: the component heads, or the conditioned network at each of ``targets (K, 2)``."""
    models = subsystem_models(exp.graph, exp.dynamics, exp.noise)
    if not conditioned:
        return {j: LearnedDesirability(networks[j], *models[j]) for j in exp.graph.agents}
    return {j: LearnedDesirability(networks[j].tasks(targets.repeat(1, len(m))), *models[j]) for j, m in exp.graph.subsystems().items()}


def round_runs(exp, cfg, networks: dict, conditioned: bool, team_round: int) -> tuple[list[TeamTrajectory], Tensor]:
    """The team runs of round ``team_round`` under the current networks and their targets ``(K, 2)``: one
    run of ``episodes`` episodes per component task, or of ``⌈episodes / targets⌉`` per drawn target."""
    team, like = cfg.learned.team, exp.starts
    generator = NoiseStreams(cfg.seed, like.device).generator("team_round", 10 * team_round + int(conditioned))
    if conditioned:
        box = cfg.learned.conditioned
        low, high = (torch.tensor(list(v), dtype=like.dtype, device=like.device) for v in (box.low, box.high))
        targets = low + (high - low) * torch.rand((team.targets, low.shape[0]), generator=generator, dtype=like.dtype, device=like.device)
        episodes = math.ceil(team.episodes / team.targets)
    else:
        targets, episodes = exp.component_targets, team.episodes
    x0 = exp.starts.expand(episodes, *exp.starts.shape).clone()
    runs = component_team_runs(exp.graph, exp.dynamics, team_values(exp, networks, conditioned, targets), x0, dt=exp.dt,
                               n_steps=exp.n_steps, disturbance=exp.disturbance, generator=generator)
    return runs, targets


def team_success(runs: list[TeamTrajectory], targets: Tensor, radius: float) -> list[float]:
    """Per run: the share of its episodes in which every agent ends within ``radius`` of the run's target."""
    return [(torch.linalg.vector_norm(r.states[-1, ..., :2] - target, dim=-1) < radius).all(-1).double().mean().item()
            for r, target in zip(runs, targets, strict=True)]


def team_rounds(exp, cfg, networks: dict, conditioned: bool, first_starts: dict, train: Callable, board, kind: str) -> dict:
    """Run ``learned.team.rounds`` rounds, training ``networks`` in place.

    ``train(j, starts, closed_loop_starts, network, team_round) -> (network, history)`` trains one
    network (resuming from its round's checkpoint where there is one). Returns the rounds' record:
    ``success`` (per round and after the last: per task or drawn target), ``histories`` (``{j: [one
    per round]}``) and ``seconds`` of team runs.
    """
    team = cfg.learned.team
    like = exp.starts.new_empty(exp.dynamics.nx)
    patterns = {key: member_pattern(team[key], 1, like, f"learned.team.{key}") for key in ("noise", "closed_loop_noise")}
    noise, closed = ({j: patterns[key].repeat(len(m)) for j, m in exp.graph.subsystems().items()} for key in patterns)
    seen, success, histories, seconds = [], [], {j: [] for j in exp.graph.agents}, 0.0
    for r in range(1, team.rounds + 2):
        start = time.perf_counter()
        runs, targets = round_runs(exp, cfg, networks, conditioned, r)
        seconds += time.perf_counter() - start
        success.append(team_success(runs, targets, cfg.radius))
        board.scalars({f"team_success/{kind}/run_{k + 1}": v for k, v in enumerate(success[-1])}, r - 1)
        if r > team.rounds:
            break
        seen += runs
        for j in exp.graph.agents:
            here = team_starts(seen, j, noise[j])
            starts = here if team.share == 1 else MixedStarts([here, first_starts[j]], [team.share, 1 - team.share])
            networks[j], history = train(j, starts, team_starts(seen, j, closed[j]), networks[j], r)
            histories[j].append(history)
    return {"success": success, "histories": histories, "seconds": seconds}
