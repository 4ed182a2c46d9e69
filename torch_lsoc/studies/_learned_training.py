"""The learned values of the continuous examples, trained: a Hydra-free study.

A few path-integral episodes of every component task first (the reference: the sampled
``V = −λ log Ẑ`` the learned one is validated against, and where a share of the training paths
may start); then per subsystem ``j`` one :class:`~torch_lsoc.continuous.learned.ValueNetwork`
with a head per component task and, where the tasks differ in their targets only, one
target-conditioned network trained over a box of targets; then, optionally, rounds on the team's
own closed loop (:mod:`._team_rounds`). Every stage writes its checkpoint (:func:`checkpoint_path`),
so a study started again on the same folder resumes where it stopped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..continuous import DistanceFinalCost, TargetDistanceFinalCost, TeamTrajectory, run_team
from ..continuous.learned import (
    BoxStarts,
    BoxTasks,
    ConditionedValueNetwork,
    GaussianStarts,
    LearnedDesirability,
    MixedStarts,
    TrainingConfig,
    TrainingDiverged,
    TrainingHistory,
    TrajectoryStarts,
    ValueNetwork,
    ValueTrainer,
    actuated_coordinates,
    subsystem_models,
)
from ._continuous import ContinuousProblem
from ._streams import NoiseStreams
from ._team_closed_loop import TeamClosedLoop, closed_loop_checkpoint, team_closed_loop_stage
from ._team_rounds import TeamRounds, team_rounds, team_training

REGION_SAMPLES = 4096  # states uniform in the region box: the inputs' normalisation
SUMMARY_STEPS = 20  # a stage's final numbers: the mean of its last steps


def checkpoint_path(folder: Path, central: int, conditioned: bool = False, team_round: int = 0) -> Path:
    """Subsystem ``central``'s checkpoint in ``folder`` after the first training (``team_round=0``)
    or after round ``team_round`` on the team's own closed loop (``team_round_<r>/``)."""
    folder = Path(folder)
    if team_round:
        folder = folder / f"team_round_{team_round}"
    return folder / f"{'conditioned_' if conditioned else ''}subsystem_{central}.pt"


def target_family(final_cost: DistanceFinalCost) -> TargetDistanceFinalCost | None:
    """The paper's final cost with the targets as an input, when every task shares ``(d, c, α)``
    (the tasks then differ in their targets only); ``None`` otherwise."""
    parts = (final_cost.scale, final_cost.offset, final_cost.bonus)
    if any(not bool((p == p[0]).all()) for p in parts):
        return None
    return TargetDistanceFinalCost(final_cost.n_members, *(p[0] for p in parts), nx_member=final_cost.nx_member,
                                   dtype=final_cost.targets.dtype, device=final_cost.targets.device)  # fmt: skip


def _agent_pattern(name: str, values, nx: int, like: Tensor) -> Tensor:
    out = torch.as_tensor(values, dtype=like.dtype, device=like.device)
    if out.shape != (nx,):
        raise ValueError(f"{name} must give one value per member state coordinate ({nx}), got {out.tolist()}")
    return out


def _named(key: str, build: Callable[[], Any], device: torch.device | str = "cpu") -> Any:
    """Build something to see that it can be built: its refusal is prefixed with ``key`` (the
    global generators, which a network's initial weights draw from, are left as they were)."""
    try:
        with _forked_generators(device):
            return build()
    except (ValueError, TypeError) as err:
        raise type(err)(f"{key}: {err}") from None


_TRAINING_KEYS = frozenset(TrainingConfig.__dataclass_fields__)


def _check_training(training: TrainingConfig, build: Callable[[], Any], duration: float) -> None:
    """What a trainer refuses, before any work, named by its ``training.<key>``: time steps the
    duration is not a multiple of, per-channel values of another length."""
    for key, dt in (("dt", training.dt), ("relative_entropy_dt", training.relative_entropy_dt)):
        if dt is not None:
            n_steps = round(duration / dt)
            if n_steps < 1 or not math.isclose(n_steps * dt, duration, rel_tol=1e-9, abs_tol=0.0):
                raise ValueError(f"training.{key} = {dt} must divide duration = {duration} (the paths end at t_f)")
    try:
        build()
    except (ValueError, TypeError) as err:  # "exploration: per-channel values ..." names the setting
        message = str(err)
        named = message.split(":")[0].split(" ")[0] in _TRAINING_KEYS
        raise type(err)(f"training.{message}" if named else f"training: {message}") from None


def _forked_generators(device: torch.device):
    """The global generators that building a network on ``device`` draws from, restored on exit:
    ``manual_seed`` reseeds CUDA's too, so a CUDA run forks that device's as well."""
    device = torch.device(device)
    cuda = device.type == "cuda"
    return torch.random.fork_rng(devices=[device.index if device.index is not None else torch.cuda.current_device()] if cuda else [])


@dataclass(frozen=True)
class TrainingStarts:
    """Where training paths start: the episode's start (perturbed by ``start_noise``) with
    probability ``from_start``; the region box at times uniform in ``[0, region_latest·t_f]`` with
    probability ``from_region``; else states of ``reference_episodes`` path-integral runs of every
    component task (perturbed by ``reference_noise``). Noises are per agent state coordinate."""

    reference_episodes: int
    reference_noise: Any
    from_start: float
    start_noise: Any
    from_region: float
    region_latest: float

    def __post_init__(self):
        for key in ("from_start", "from_region"):
            if not 0 <= getattr(self, key) <= 1:
                raise ValueError(f"starts.{key} must be in [0, 1], got {getattr(self, key)}")
        if self.from_start + self.from_region > 1:
            raise ValueError(f"starts.from_start + from_region must be at most 1, got {self.from_start} + {self.from_region}")
        if not 0 <= self.region_latest < 1:
            raise ValueError(f"starts.region_latest must be in [0, 1) (a share of the duration), got {self.region_latest}")
        if isinstance(self.reference_episodes, bool) or not isinstance(self.reference_episodes, int) or self.reference_episodes < 1:
            raise ValueError(f"starts.reference_episodes must be a positive integer, got {self.reference_episodes!r}")


@dataclass(frozen=True)
class LearnedTraining:
    """What to train: ``network`` the keyword arguments of the value networks (width, depth,
    activation, …); ``training`` the first training's :class:`TrainingConfig`; ``region (low,
    high)`` one agent's state box the inputs are normalised over; ``conditioned (low, high)`` the
    target box of the target-conditioned networks, or ``None`` for none; ``team`` the rounds on the
    team's own closed loop, or ``None``; ``team_closed_loop`` the last stage, on the team's
    closed-loop cost (:mod:`._team_closed_loop`), or ``None``."""

    network: dict
    training: TrainingConfig
    starts: TrainingStarts
    region: tuple[Any, Any]
    conditioned: tuple[Any, Any] | None = None
    team: TeamRounds | None = None
    team_closed_loop: TeamClosedLoop | None = None

    def check(self, problem: ContinuousProblem) -> None:
        """Clear errors for settings that do not fit ``problem``, before any work."""
        nx, like = problem.dynamics.nx, problem.starts
        if not problem.graph.subsystems():
            raise ValueError("graph: no subsystems")
        _agent_pattern("starts.reference_noise", self.starts.reference_noise, nx, like)
        _agent_pattern("starts.start_noise", self.starts.start_noise, nx, like)
        low, high = (_agent_pattern(f"region.{key}", v, nx, like) for key, v in zip(("low", "high"), self.region, strict=True))
        _named("region", lambda: BoxStarts(low, high, dtype=like.dtype, device=like.device))
        if self.conditioned is not None:
            _named("conditioned", lambda: BoxTasks(*self.conditioned, dtype=like.dtype, device=like.device))
        j = problem.graph.agents[0]
        dynamics, noise = subsystem_models(problem.graph, problem.dynamics, problem.noise)[j]
        network = _named("network", lambda: ValueNetwork(problem.final[j], lam=problem.noise.lam, t_final=problem.duration,
                                                         actuated=actuated_coordinates(dynamics, like.new_ones(1, dynamics.nx)),
                                                         dtype=like.dtype, device=like.device, **self.network), like.device)  # fmt: skip
        # One subsystem's trainer, untrained: what it refuses would otherwise come after the reference episodes.
        starts = GaussianStarts(like.new_zeros(network.nx), like.new_ones(network.nx))
        _check_training(self.training, lambda: ValueTrainer(network, dynamics, noise, problem.running[j], starts, self.training),
                        problem.duration)
        if self.team is not None:
            self.team.check(nx)
        if self.team_closed_loop is not None:
            self.team_closed_loop.check()


@dataclass(frozen=True)
class TrainingHooks:
    """What a caller sees of a training while it runs: ``started(tag, team_round, training)`` before
    each stage, ``step(tag, step, record)`` after every optimisation step (``step`` counts over the
    stages of one network), ``team_success(kind, index, success)`` per round's team runs,
    ``closed_loop(kind, step, record)`` after every step of the team closed-loop stage."""

    started: Callable[[str, int, TrainingConfig], None] = lambda tag, team_round, training: None
    step: Callable[[str, int, dict], None] = lambda tag, step, record: None
    team_success: Callable[[str, int, list[float]], None] = lambda kind, index, success: None
    closed_loop: Callable[[str, int, dict], None] = lambda kind, step, record: None


@dataclass(frozen=True)
class StageSummary:
    """One training stage's final numbers (the mean of its last steps)."""

    final_loss: float
    final_loss_per_task: list[float]
    final_relative_entropy: float | None  # each task's mean closed-loop cost, summed over the tasks, over the value scale

    @classmethod
    def of(cls, history: TrainingHistory) -> StageSummary:
        tail, per_task, entropy = (v[-SUMMARY_STEPS:] for v in (history.loss, history.per_task, history.relative_entropy))
        return cls(sum(tail) / len(tail), [sum(v) / len(per_task) for v in zip(*per_task, strict=True)],
                   sum(entropy) / len(entropy) if entropy else None)  # fmt: skip


@dataclass(frozen=True)
class SubsystemTraining:
    """One network's training: the first stage's steps, the final network's summary (its last
    stage's), each team round's, and (component networks) its validation against the reference."""

    train_s: float
    wall_s: float
    steps: int
    relative_entropy_steps: int
    summary: StageSummary
    team_rounds: list[dict]
    value_scale: float
    checkpoint: str
    V_rel_rms: list[float] | None = None
    control_rel_l2: list[float] | None = None

    def as_dict(self) -> dict:
        out = {"train_s": self.train_s, "wall_s": self.wall_s, "steps": self.steps, "relative_entropy_steps": self.relative_entropy_steps,
               **vars(self.summary), "team_rounds": self.team_rounds, "value_scale": self.value_scale, "checkpoint": self.checkpoint}  # fmt: skip
        if self.V_rel_rms is not None:
            out.update(V_rel_rms=self.V_rel_rms, control_rel_l2=self.control_rel_l2)
        return out


@dataclass(frozen=True)
class LearnedTrainingResult:
    """Every network's training (``subsystems``, by tag), whether conditioned networks were trained,
    each kind's team-round success, the reference runs' cost; and for figures: every network's
    loss over all its stages (``losses``), the learned and sampled ``V`` along episode 0 of every
    component's reference run (``along_reference {tag: {"V_learned", "V_sampled"}}``, on ``times``)."""

    subsystems: dict[str, SubsystemTraining]
    conditioned: bool
    team: dict[str, dict]
    reference_episodes: int
    reference_s: float
    losses: dict[str, list[float]] = field(default_factory=dict)
    along_reference: dict[str, dict] = field(default_factory=dict)
    times: list[float] = field(default_factory=list)
    team_closed_loop: dict[str, dict] = field(default_factory=dict)  # per kind: the last stage's record

    def as_dict(self, config: dict) -> dict:
        """``results.json``: ``config`` is the run's resolved configuration."""
        subsystems = {tag: s.as_dict() for tag, s in self.subsystems.items()}
        return {
            "subsystems": subsystems,
            "conditioned": self.conditioned,
            # Per kind: each round's team success per task (or drawn target) before its training, and after the last.
            "team": self.team,
            # Per kind: the team closed-loop stage's steps, seconds and, per step, its loss and each subsystem's cost and path loss.
            "team_closed_loop": self.team_closed_loop,
            "reference": {"episodes": self.reference_episodes, "seconds": self.reference_s},
            "timings": {"reference_s": self.reference_s, "train_s": sum(e["train_s"] for e in subsystems.values())
                        + sum(e["train_s"] for e in self.team_closed_loop.values())},
            "config": config,
        }


def reference_runs(problem: ContinuousProblem, episodes: int, streams: NoiseStreams) -> list[TeamTrajectory]:
    """``episodes`` path-integral runs of every component task (the continuous study's controller)."""
    x0 = problem.starts.expand(episodes, *problem.starts.shape).clone()
    runs = []
    for f in range(problem.n_tasks):
        controllers = problem.build_controllers(streams.generator("reference_controller", f), task=f)
        runs.append(run_team(problem.graph, problem.dynamics, controllers, x0, dt=problem.dt, n_steps=problem.n_steps,
                             disturbance=problem.disturbance, generator=streams.generator("reference_plant", f)))  # fmt: skip
    return runs


class _Study:
    """One study's state: the problem, what to train, the streams, the hooks and the checkpoints."""

    def __init__(self, problem: ContinuousProblem, spec: LearnedTraining, streams: NoiseStreams, folder: Path,
                 hooks: TrainingHooks, progress: bool):  # fmt: skip
        self.problem, self.spec, self.streams, self.folder, self.hooks, self.progress = problem, spec, streams, folder, hooks, progress
        self.models = subsystem_models(problem.graph, problem.dynamics, problem.noise)
        self.members = problem.graph.subsystems()

    def pattern(self, values, j: int) -> Tensor:
        return _agent_pattern("pattern", values, self.problem.dynamics.nx, self.problem.starts).repeat(len(self.members[j]))

    def episode_starts(self, j: int) -> GaussianStarts:
        """Subsystem ``j``'s members at the episode's start, perturbed, at ``t = 0``: where the closed
        loop starts (and the relative-entropy phase's paths)."""
        start = self.problem.starts[[a - 1 for a in self.members[j]]].flatten()
        return GaussianStarts(start, self.pattern(self.spec.starts.start_noise, j))

    def region_box(self, j: int, latest: float = 0.0) -> BoxStarts:
        low, high = (self.pattern(v, j) for v in self.spec.region)
        return BoxStarts(low, high, latest=latest, dtype=low.dtype, device=low.device)

    def first_starts(self, j: int, references: list[TeamTrajectory]) -> MixedStarts:
        """The first training's starts: the episode's start, the region box, the reference states, in their shares."""
        s = self.spec.starts
        states = torch.cat([r.subsystem_states(j) for r in references], dim=1)  # (T+1, F·E, nx_j)
        parts = [
            (self.episode_starts(j), s.from_start),
            (self.region_box(j, latest=s.region_latest * self.problem.duration), s.from_region),
            (TrajectoryStarts(states, references[0].times, self.pattern(s.reference_noise, j)), 1 - s.from_start - s.from_region),
        ]
        used = [(part, share) for part, share in parts if share > 0]
        return MixedStarts([p for p, _ in used], [w for _, w in used])

    def new_network(self, j: int, conditioned: bool):
        """Subsystem ``j``'s untrained network (seeded per subsystem and kind)."""
        p = self.problem
        dynamics, _ = self.models[j]
        kind, final = (ConditionedValueNetwork, target_family(p.final[j])) if conditioned else (ValueNetwork, p.final[j])
        # Its initial weights from its own seed, without touching the caller's global generator.
        with _forked_generators(p.starts.device):
            torch.manual_seed(self.spec.training.seed + 100 * j + (50 if conditioned else 0))
            return kind(final, lam=p.noise.lam, t_final=p.duration, dtype=p.starts.dtype, device=p.starts.device,
                        actuated=actuated_coordinates(dynamics, p.starts.new_ones(1, dynamics.nx)), **self.spec.network)  # fmt: skip

    def train(self, j: int, conditioned: bool, starts, closed_loop_starts, network=None, team_round: int = 0,
              step_offset: int = 0) -> tuple[Any, TrainingHistory]:  # fmt: skip
        """Train (or resume from its checkpoint) subsystem ``j``'s network. ``network=None``: a new one,
        normalised over the region box; else ``network`` trained further in round ``team_round``."""
        dynamics, noise = self.models[j]
        fresh = network is None
        network = self.new_network(j, conditioned) if fresh else network
        training = self.spec.training if not team_round else team_training(self.spec.training, self.spec.team, team_round)
        tasks = None
        if conditioned:
            low, high = self.spec.conditioned
            tasks = BoxTasks(low, high, repeat=len(self.members[j]), dtype=self.problem.starts.dtype, device=self.problem.starts.device)
        tag = network_tag(j, conditioned)
        region = None
        if fresh:
            region = self.region_box(j).sample(REGION_SAMPLES, self.streams.generator("region"))[0]
        trainer = ValueTrainer(network, dynamics, noise, self.problem.running[j], starts, training, tasks=tasks,
                               normalise_from=region, normalised=not fresh, closed_loop_starts=closed_loop_starts,
                               checkpoint=checkpoint_path(self.folder, j, conditioned, team_round),
                               callback=lambda step, record: self.hooks.step(tag, step_offset + step, record))  # fmt: skip
        self.hooks.started(tag, team_round, training)
        stage = f" (team round {team_round})" if team_round else ""
        try:
            history = trainer.train(progress=self.progress)
        except TrainingDiverged as err:
            raise TrainingDiverged(f"{tag}{stage}: {err}") from None
        except ValueError as err:  # a checkpoint in the folder that is not this study's
            raise ValueError(f"{tag}{stage}: {err}") from None
        return network, history

    def along_reference(self, network, j: int, references: list[TeamTrajectory]) -> dict:
        """Learned against sampled along episode 0 of every component's reference run: ``V`` and controls."""
        model = LearnedDesirability(network, *self.models[j])
        lam, out = self.problem.noise.lam, {"V_learned": [], "V_sampled": [], "V_rel_rms": [], "control_rel_l2": []}
        for f, ref in enumerate(references):
            states, times = ref.subsystem_states(j)[:-1, 0], ref.times[:-1]  # (n, nx_j)
            estimate = [model.estimate(states[n], float(times[n])) for n in range(states.shape[0])]
            v = torch.stack([-lam * e.log_z[f] for e in estimate])
            u = torch.stack([e.control[f] for e in estimate])
            v_pi, u_pi = -lam * ref.log_z[:, 0, j - 1], ref.joint_controls[j][:, 0]
            out["V_learned"].append(v.tolist())
            out["V_sampled"].append(v_pi.tolist())
            out["V_rel_rms"].append(((v - v_pi).pow(2).mean() / v_pi.pow(2).mean()).sqrt().item())
            out["control_rel_l2"].append(((u - u_pi).pow(2).sum() / u_pi.pow(2).sum()).sqrt().item())
        return out


def network_tag(j: int, conditioned: bool) -> str:
    """The name of subsystem ``j``'s network in results, checkpoints and logs."""
    return f"{'conditioned_' if conditioned else ''}subsystem_{j}"


def conditioned_wanted(problem: ContinuousProblem, spec: LearnedTraining) -> bool:
    """A target-conditioned network is trained where it is asked for and the tasks differ in their targets only."""
    targets_differ = problem.component_targets.unique(dim=0).shape[0] > 1
    return spec.conditioned is not None and targets_differ and all(target_family(f) is not None for f in problem.final.values())


def learned_training_study(problem: ContinuousProblem, spec: LearnedTraining, *, streams: NoiseStreams, folder: Path,
                           hooks: TrainingHooks = TrainingHooks(), progress: bool = True) -> LearnedTrainingResult:  # fmt: skip
    """Train every subsystem's networks of ``problem`` as ``spec`` says, checkpoints in ``folder``.

    Raises ``ValueError`` for settings that do not fit the problem (before any work) and for a
    checkpoint in ``folder`` of another problem, :class:`TrainingDiverged` naming the network and
    stage whose loss stopped being finite (its last good checkpoint kept).
    """
    spec.check(problem)
    study = _Study(problem, spec, streams, Path(folder), hooks, progress)
    start = time.perf_counter()
    references = reference_runs(problem, spec.starts.reference_episodes, streams)
    reference_s = time.perf_counter() - start
    subsystems, losses, along, team, closed = {}, {}, {}, {}, {}
    kinds = [False] + ([True] if conditioned_wanted(problem, spec) else [])
    for conditioned in kinds:
        kind = "conditioned" if conditioned else "components"
        networks, stages, first_starts = {}, {}, {}
        for j in problem.graph.agents:
            start = time.perf_counter()
            first_starts[j] = study.first_starts(j, references)
            networks[j], history = study.train(j, conditioned, first_starts[j], study.episode_starts(j))
            stages[j] = [(history, time.perf_counter() - start)]

        def train(j, starts, closed_loop_starts, network, team_round, conditioned=conditioned, stages=stages):
            start, offset = time.perf_counter(), sum(len(h.loss) for h, _ in stages[j])
            out = study.train(j, conditioned, starts, closed_loop_starts, network, team_round, offset)
            stages[j].append((out[1], time.perf_counter() - start))
            return out

        if spec.team is not None and spec.team.rounds > 0:
            rounds = team_rounds(problem, spec, streams, networks, conditioned, first_starts, train,
                                 lambda index, success, kind=kind: hooks.team_success(kind, index, success))  # fmt: skip
            team[kind] = {"success": rounds["success"], "seconds": rounds["seconds"]}
        if spec.team_closed_loop is not None and spec.team_closed_loop.steps > 0:
            closed[kind] = team_closed_loop_stage(problem, spec, networks, conditioned, folder, hooks.closed_loop, progress)
        for j in problem.graph.agents:
            tag = network_tag(j, conditioned)
            (history, _), last = stages[j][0], stages[j][-1][0]
            losses[tag] = [v for h, _ in stages[j] for v in h.loss]
            validation = {} if conditioned else study.along_reference(networks[j], j, references)
            if validation:
                along[tag] = {k: validation[k] for k in ("V_learned", "V_sampled")}
            subsystems[tag] = SubsystemTraining(
                train_s=sum(h.seconds for h, _ in stages[j]), wall_s=sum(w for _, w in stages[j]), steps=len(history.loss),
                relative_entropy_steps=len(history.relative_entropy),
                # The final network's: the last steps of its last stage (the first training or the last team round).
                summary=StageSummary.of(last),
                team_rounds=[{"steps": len(h.loss), "relative_entropy_steps": len(h.relative_entropy), "train_s": h.seconds,
                              **vars(StageSummary.of(h))} for h, _ in stages[j][1:]],
                value_scale=networks[j].value_scale.item(),
                checkpoint=str(closed_loop_checkpoint(folder, j, conditioned) if kind in closed
                               else checkpoint_path(folder, j, conditioned, len(stages[j]) - 1)),
                V_rel_rms=validation.get("V_rel_rms"), control_rel_l2=validation.get("control_rel_l2"),
            )  # fmt: skip
    return LearnedTrainingResult(subsystems, kinds[-1], team, spec.starts.reference_episodes, reference_s, losses, along,
                                 references[0].times[:-1].tolist(), closed)  # fmt: skip
