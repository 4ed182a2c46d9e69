"""Rounds of learned-value training on the team's own closed loop.

Each subsystem's network is first trained on its own model, in which every member follows that
network. In the team each agent follows its own subsystem's network, so a subsystem's members
reach joint states its training never saw. Each round runs the team under the learned values
(every agent on its own subsystem's network; ``episodes`` runs of every component task, or of
``targets`` targets drawn from the conditioned box, from the episode's start under the plant
disturbance) and trains every network further, from where the last round left it, with its
normalisation kept, on the joint states of all rounds' team runs so far (dataset aggregation):
``steps`` path-loss steps from those states (perturbed by ``noise``; a ``share`` of the starts,
the rest from the first training's), then ``relative_entropy_steps`` closed-loop steps from them
(perturbed by ``closed_loop_noise``), both at ``lr``. Each round's team success (every agent within
``radius`` of its target at the end) is recorded before the round trains, and once more after the last.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..continuous import TeamTrajectory
from ..continuous.learned import LearnedDesirability, MixedStarts, TrainingConfig, component_team_runs, team_starts
from ._continuous import ContinuousProblem
from ._learned import subsystem_models
from ._streams import NoiseStreams

COUNTS = ("rounds", "episodes", "targets", "steps", "relative_entropy_steps")
MAY_BE_ZERO = ("rounds", "relative_entropy_steps")


@dataclass(frozen=True)
class TeamRounds:
    """The rounds (see the module): counts, the rounds' learning rate, the share of starts from the
    team runs, per agent state coordinate the s.d. of the starts' ``noise`` and ``closed_loop_noise``,
    and the success ``radius``."""

    rounds: int
    episodes: int
    targets: int
    steps: int
    relative_entropy_steps: int
    lr: float
    share: float
    noise: Any
    closed_loop_noise: Any
    radius: float

    def check(self, nx: int) -> None:
        """Clear errors before any training (``nx``: one agent's state size)."""
        for key in COUNTS:
            value, least = getattr(self, key), 0 if key in MAY_BE_ZERO else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"team.{key} must be a {'non-negative' if least == 0 else 'positive'} integer, got {value!r}")
        if not self.lr > 0:
            raise ValueError(f"team.lr must be positive, got {self.lr}")
        if not 0 < self.share <= 1:
            raise ValueError(f"team.share must be in (0, 1], got {self.share}")
        for key in ("noise", "closed_loop_noise"):
            values = list(getattr(self, key))
            if len(values) != nx or any(not v >= 0 for v in values):
                raise ValueError(f"team.{key} must give one s.d. >= 0 per agent state coordinate ({nx}), got {values}")
        if not self.radius > 0:
            raise ValueError(f"team.radius must be positive, got {self.radius}")


def team_training(training: TrainingConfig, team: TeamRounds, team_round: int) -> TrainingConfig:
    """Round ``team_round``'s training configuration: the first one's, with the round's steps,
    learning rate and its own random stream."""
    return dataclasses.replace(training, steps=team.steps, relative_entropy_steps=team.relative_entropy_steps, lr=team.lr,
                               relative_entropy_lr=team.lr, seed=training.seed + 1000 * team_round)  # fmt: skip


def team_values(problem: ContinuousProblem, networks: dict, conditioned: bool, targets: Tensor) -> dict[int, LearnedDesirability]:
    """``{j: learned model}``: the component heads, or the conditioned network at each of ``targets (K, 2)``."""
    models = subsystem_models(problem.graph, problem.dynamics, problem.noise)
    if not conditioned:
        return {j: LearnedDesirability(networks[j], *models[j]) for j in problem.graph.agents}
    return {j: LearnedDesirability(networks[j].tasks(targets.repeat(1, len(m))), *models[j])
            for j, m in problem.graph.subsystems().items()}  # fmt: skip


def round_runs(problem: ContinuousProblem, team: TeamRounds, box, streams: NoiseStreams, networks: dict, conditioned: bool,
               team_round: int) -> tuple[list[TeamTrajectory], Tensor]:  # fmt: skip
    """The team runs of round ``team_round`` under the current networks and their targets ``(K, 2)``: one
    run of ``episodes`` episodes per component task, or of ``⌈episodes / targets⌉`` per target drawn from ``box``."""
    like = problem.starts
    generator = streams.generator("team_round", 10 * team_round + int(conditioned))
    if conditioned:
        low, high = (torch.as_tensor(v, dtype=like.dtype, device=like.device) for v in box)
        targets = low + (high - low) * torch.rand((team.targets, low.shape[0]), generator=generator, dtype=like.dtype, device=like.device)
        episodes = math.ceil(team.episodes / team.targets)
    else:
        targets, episodes = problem.component_targets, team.episodes
    x0 = problem.starts.expand(episodes, *problem.starts.shape).clone()
    runs = component_team_runs(problem.graph, problem.dynamics, team_values(problem, networks, conditioned, targets), x0,
                               dt=problem.dt, n_steps=problem.n_steps, disturbance=problem.disturbance, generator=generator)  # fmt: skip
    return runs, targets


def team_success(runs: list[TeamTrajectory], targets: Tensor, radius: float) -> list[float]:
    """Per run: the share of its episodes in which every agent ends within ``radius`` of the run's target."""
    return [(torch.linalg.vector_norm(r.states[-1, ..., :2] - target, dim=-1) < radius).all(-1).double().mean().item()
            for r, target in zip(runs, targets, strict=True)]  # fmt: skip


def team_rounds(problem: ContinuousProblem, spec, streams: NoiseStreams, networks: dict, conditioned: bool, first_starts: dict,
                train: Callable, report: Callable[[int, list[float]], None]) -> dict:  # fmt: skip
    """Run ``spec.team.rounds`` rounds, training ``networks`` in place.

    ``train(j, starts, closed_loop_starts, network, team_round) -> (network, history)`` trains one
    network (resuming from its round's checkpoint where there is one); ``report(index, success)``
    sees each round's success as it is measured. Returns ``success`` (per round and after the last:
    per task or drawn target), ``histories`` (``{j: [one per round]}``) and ``seconds`` of team runs.
    """
    team = spec.team
    like = problem.starts
    patterns = {key: torch.as_tensor(list(getattr(team, key)), dtype=like.dtype, device=like.device) for key in ("noise", "closed_loop_noise")}
    noise, closed = ({j: patterns[key].repeat(len(m)) for j, m in problem.graph.subsystems().items()} for key in patterns)
    seen, success, histories, seconds = [], [], {j: [] for j in problem.graph.agents}, 0.0
    for r in range(1, team.rounds + 2):
        start = time.perf_counter()
        runs, targets = round_runs(problem, team, spec.conditioned, streams, networks, conditioned, r)
        seconds += time.perf_counter() - start
        success.append(team_success(runs, targets, team.radius))
        report(r - 1, success[-1])
        if r > team.rounds:
            break
        seen += runs
        for j in problem.graph.agents:
            here = team_starts(seen, j, noise[j])
            starts = here if team.share == 1 else MixedStarts([here, first_starts[j]], [team.share, 1 - team.share])
            networks[j], history = train(j, starts, team_starts(seen, j, closed[j]), networks[j], r)
            histories[j].append(history)
    return {"success": success, "histories": histories, "seconds": seconds}
