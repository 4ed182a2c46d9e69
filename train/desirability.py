"""Learned desirabilities of the paper's continuous examples (configs/desirability.yaml).

    python train/desirability.py                          # experiment=new_target (paper Example 2)
    python train/desirability.py experiment=final_cost    # paper Example 1
    python train/desirability.py learned.training.steps=3000 learned.network.width=256
    python train/continuous.py learned_from=RUN_DIR       # the closed-loop modes of the learned values

One run: a few path-integral episodes of every component task (the reference: the sampled
``V = −λ log Ẑ`` the learned one is compared with, and where a share of the training paths may
start, ``learned.starts``); then per
subsystem ``j`` one :class:`~torch_lsoc.continuous.learned.ValueNetwork` with a head per
component task, trained on the path loss from the library's own rollouts, and (where the tasks
differ in their targets only) one target-conditioned network trained over a box of targets.
Writes the checkpoints under ``learned/``, ``results.json`` (training time, final losses,
validation errors), figures (loss curves; learned vs sampled ``V`` along a component trajectory)
and a tensorboard run (losses, learning rate, gradient norm, per task). A run killed part way and
started again with the same configuration and ``hydra.run.dir`` resumes from its checkpoints.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from common.config import ConfigError, config_errors, explicit_keys, instantiate, run_hydra, task_objective
from common.learned import checkpoint_path, member_pattern, target_family
from common.logging import TensorboardRun, print_outputs, run_name
from common.plots import loss_curves, save_figure, success_by_round, value_along_path
from common.results import write_results
from common.rundir import claimed, identity
from common.timing import Stopwatch
from continuous import CONFIGS, ContinuousConfig, build, shrink
from desirability_team import check_team, team_rounds, team_training
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf
from torch import Tensor

from torch_lsoc.continuous import TeamTrajectory, run_team
from torch_lsoc.continuous.learned import (
    BoxStarts,
    BoxTasks,
    ConditionedValueNetwork,
    GaussianStarts,
    LearnedDesirability,
    MixedStarts,
    TrainingDiverged,
    TrajectoryStarts,
    ValueNetwork,
    ValueTrainer,
    actuated_coordinates,
)
from torch_lsoc.studies import ContinuousProblem, NoiseStreams, subsystem_models

ENTRY = "desirability"
# quick=true: a few seconds, whatever the experiment (tests, a first look).
QUICK = {"seeds": 2, "duration": 1.0, "controller.n_rollouts": 8, "controller.horizon": 3,
         "learned.training.steps": 8, "learned.training.paths": 16, "learned.training.checkpoint_every": 4,
         "learned.starts.reference_episodes": 1, "learned.network.width": 16, "learned.training.dt": 0.2,
         "learned.training.relative_entropy_steps": 4, "learned.training.relative_entropy_paths": 16,
         "learned.team.rounds": 1, "learned.team.episodes": 2, "learned.team.targets": 2, "learned.team.steps": 4,
         "learned.team.relative_entropy_steps": 4}
REGION_SAMPLES = 4096


@dataclass
class DesirabilityConfig(ContinuousConfig):
    """Schema of configs/desirability.yaml: the continuous experiment's problem plus ``learned``."""

    learned: Any = MISSING  # {network, training (TrainingConfig node), starts, region, conditioned}
    objective: str = "subsystems.*.final_loss"  # what the task returns: the final training losses, summed


ConfigStore.instance().store(name="desirability_schema", node=DesirabilityConfig)


def reference_runs(exp: ContinuousProblem, cfg: DictConfig, episodes: int) -> list[TeamTrajectory]:
    """``episodes`` path-integral runs of every component task (the continuous experiment's controller)."""
    x0 = exp.starts.expand(episodes, *exp.starts.shape).clone()
    streams, runs = NoiseStreams(cfg.seed, exp.starts.device), []
    for f in range(exp.n_tasks):
        controllers = exp.build_controllers(streams.generator("reference_controller", f), task=f)
        runs.append(run_team(exp.graph, exp.dynamics, controllers, x0, dt=exp.dt, n_steps=exp.n_steps, disturbance=exp.disturbance,
                             generator=streams.generator("reference_plant", f)))
    return runs


def episode_starts(exp: ContinuousProblem, cfg: DictConfig, j: int) -> GaussianStarts:
    """Subsystem ``j``'s members at the episode's start, perturbed by ``learned.starts.start_noise``, at ``t = 0``:
    where the closed loop of the experiment starts (and the relative-entropy phase's paths)."""
    members = exp.graph.subsystems()[j]
    start = exp.starts[[a - 1 for a in members]].flatten()
    return GaussianStarts(start, member_pattern(cfg.learned.starts.start_noise, len(members), start, "learned.starts.start_noise"))


def starts_for(exp: ContinuousProblem, cfg: DictConfig, j: int, references: list[TeamTrajectory]):
    """Training starts of subsystem ``j``: the episode's start (perturbed), the region box at random
    times, and reference states of every task (perturbed), in the configured shares."""
    members = exp.graph.subsystems()[j]
    M = len(members)
    states = torch.cat([r.subsystem_states(j) for r in references], dim=1)  # (T+1, F·E, nx_j)
    s = cfg.learned.starts
    shares = {"from_start": s.from_start, "from_region": s.from_region}
    for key, share in shares.items():
        if not 0 <= share <= 1:
            raise ConfigError(f"learned.starts.{key} must be in [0, 1], got {share}")
    if s.from_start + s.from_region > 1:
        raise ConfigError(f"learned.starts.from_start + from_region must be at most 1, got {s.from_start} + {s.from_region}")
    parts = {
        "start": (episode_starts(exp, cfg, j), s.from_start),
        "region": (region_box(exp, cfg, j, latest=s.region_latest * cfg.duration), s.from_region),
        "reference": (TrajectoryStarts(states, references[0].times, member_pattern(s.reference_noise, M, states, "learned.starts.reference_noise")),
                      1 - s.from_start - s.from_region),
    }
    used = [(part, share) for part, share in parts.values() if share > 0]
    return MixedStarts([p for p, _ in used], [w for _, w in used])


def region_box(exp: ContinuousProblem, cfg: DictConfig, j: int, latest: float = 0.0) -> BoxStarts:
    """The configured region box, repeated over the members of subsystem ``j``, with start times in ``[0, latest]``."""
    M = len(exp.graph.subsystems()[j])
    like = exp.starts.new_empty(M * exp.dynamics.nx)
    low = member_pattern(cfg.learned.region.low, M, like, "learned.region.low")
    high = member_pattern(cfg.learned.region.high, M, like, "learned.region.high")
    if not 0 <= latest < cfg.duration:
        raise ConfigError(f"learned.starts.region_latest must be in [0, 1) (a share of the duration), got {latest / cfg.duration}")
    with config_errors("learned.region"):
        return BoxStarts(low, high, latest=latest, dtype=like.dtype, device=like.device)


def region_states(exp: ContinuousProblem, cfg: DictConfig, j: int) -> Tensor:
    """States uniform in the configured region box, repeated over the members: the normalisation."""
    return region_box(exp, cfg, j).sample(REGION_SAMPLES, NoiseStreams(cfg.seed, exp.starts.device).generator("region"))[0]


def conditioned_wanted(exp: ContinuousProblem, cfg: DictConfig) -> bool:
    """A target-conditioned network is trained where it is asked for and the tasks differ in their targets."""
    targets_differ = exp.component_targets.unique(dim=0).shape[0] > 1
    return bool(cfg.learned.conditioned.enabled) and targets_differ and all(target_family(f) is not None for f in exp.final.values())


def new_network(exp: ContinuousProblem, cfg: DictConfig, j: int, conditioned: bool):
    """Subsystem ``j``'s untrained network (seeded per subsystem and kind)."""
    dynamics, _ = subsystem_models(exp.graph, exp.dynamics, exp.noise)[j]
    net_cfg = OmegaConf.to_container(cfg.learned.network)
    probe = exp.starts.new_ones(1, dynamics.nx)
    kind, final = (ConditionedValueNetwork, target_family(exp.final[j])) if conditioned else (ValueNetwork, exp.final[j])
    torch.manual_seed(cfg.learned.training.seed + 100 * j + (50 if conditioned else 0))
    with config_errors("learned.network"):
        return kind(final, lam=exp.noise.lam, t_final=cfg.duration, actuated=actuated_coordinates(dynamics, probe),
                    dtype=exp.starts.dtype, device=exp.starts.device, **net_cfg)


def train_subsystem(exp, cfg, j, run_dir, board, conditioned: bool, starts, closed_loop_starts, network=None, team_round: int = 0,
                    step_offset: int = 0):
    """Train (or resume) subsystem ``j``'s network; ``(network, history)``. ``network=None``: a new
    one, normalised over the region box; else ``network`` trained further (round ``team_round`` on
    the team's states, :mod:`desirability_team`), its normalisation kept."""
    dynamics, noise = subsystem_models(exp.graph, exp.dynamics, exp.noise)[j]
    fresh = network is None
    network = new_network(exp, cfg, j, conditioned) if fresh else network
    with config_errors("learned.training"):
        training = instantiate(cfg.learned.training, "learned.training")
    if team_round:
        with config_errors("learned.team"):
            training = team_training(training, cfg.learned.team, team_round)
    tasks = None
    if conditioned:
        c = cfg.learned.conditioned
        with config_errors("learned.conditioned"):
            tasks = BoxTasks(c.low, c.high, repeat=len(exp.graph.subsystems()[j]), dtype=exp.starts.dtype, device=exp.starts.device)
    tag = f"{'conditioned_' if conditioned else ''}subsystem_{j}"

    def log(step: int, record: dict) -> None:
        board.scalars({f"loss/{tag}": record["loss"], f"lr/{tag}": record["lr"], f"grad_norm/{tag}": record["grad_norm"],
                       **{f"loss/{tag}/task_{f + 1}": v for f, v in enumerate(record["per_task"])},
                       **({f"relative_entropy/{tag}": record["relative_entropy"]} if "relative_entropy" in record else {})},
                      step_offset + step)

    with config_errors("learned"):
        trainer = ValueTrainer(network, dynamics, noise, exp.running[j], starts, training, tasks=tasks,
                               normalise_from=region_states(exp, cfg, j) if fresh else None, normalised=not fresh,
                               closed_loop_starts=closed_loop_starts, checkpoint=checkpoint_path(run_dir, j, conditioned, team_round),
                               callback=log)
    stage = f" (team round {team_round})" if team_round else ""
    print(f"training {tag}{stage} ({training.steps} steps, then {training.relative_entropy_steps} relative-entropy steps)",
          file=sys.stderr, flush=True)
    try:
        history = trainer.train(progress=cfg.progress)
    except TrainingDiverged as err:
        raise ConfigError(f"learned.training: {tag}{stage}: {err}") from None
    except ValueError as err:  # a checkpoint in the run directory that is not this run's
        raise ConfigError(f"learned: {tag}{stage}: {err}") from None
    return network, history


def stage_summary(history) -> dict:
    """One training stage's final numbers: the mean of its last 20 steps."""
    tail, entropy = history.loss[-20:], history.relative_entropy[-20:]
    return {"final_loss": sum(tail) / len(tail),
            "final_loss_per_task": [sum(v) / len(history.per_task[-20:]) for v in zip(*history.per_task[-20:], strict=True)],
            # The closed loop's mean cost over the value scale.
            "final_relative_entropy": sum(entropy) / len(entropy) if entropy else None}


def team_rounds_wanted(cfg: DictConfig) -> bool:
    team = cfg.learned.get("team")
    return team is not None and team.rounds > 0


def along_reference(exp: ContinuousProblem, network, j: int, references: list[TeamTrajectory]) -> dict:
    """Learned against sampled along episode 0 of every component's reference run: ``V`` and controls."""
    dynamics, noise = subsystem_models(exp.graph, exp.dynamics, exp.noise)[j]
    model = LearnedDesirability(network, dynamics, noise)
    lam, out = exp.noise.lam, {"V_learned": [], "V_sampled": [], "V_rel_rms": [], "control_rel_l2": []}
    for f, ref in enumerate(references):
        states = ref.subsystem_states(j)[:-1, 0]  # (n, nx_j)
        times = ref.times[:-1]
        estimate = [model.estimate(states[n], float(times[n])) for n in range(states.shape[0])]
        v = torch.stack([-lam * e.log_z[f] for e in estimate])
        u = torch.stack([e.control[f] for e in estimate])
        v_pi, u_pi = -lam * ref.log_z[:, 0, j - 1], ref.joint_controls[j][:, 0]
        out["V_learned"].append(v.tolist())
        out["V_sampled"].append(v_pi.tolist())
        out["V_rel_rms"].append(((v - v_pi).pow(2).mean() / v_pi.pow(2).mean()).sqrt().item())
        out["control_rel_l2"].append(((u - u_pi).pow(2).sum() / u_pi.pow(2).sum()).sqrt().item())
    return out


def run(cfg: DictConfig, run_dir: Path, explicit=()) -> dict:
    """One run into ``run_dir`` (claimed after every check); ``results.json`` is written last."""
    ours = identity(ENTRY, cfg)
    cfg = shrink(cfg, explicit, QUICK)
    exp = build(cfg)
    if not exp.graph.subsystems():
        raise ConfigError("graph: no subsystems")
    if cfg.learned.get("team") is not None:
        check_team(cfg.learned.team, exp.dynamics.nx)
    with claimed(Path(run_dir), ours):
        return train_all(exp, cfg, Path(run_dir))


def train_all(exp: ContinuousProblem, cfg: DictConfig, run_dir: Path) -> dict:
    board = TensorboardRun(run_dir / "tensorboard" / run_name(f"{ENTRY}_{cfg.name}", cfg.seed))
    watch = Stopwatch()
    with watch("reference_s"):
        references = reference_runs(exp, cfg, cfg.learned.starts.reference_episodes)
    subsystems, figures, histories, team = {}, [], {}, {}
    kinds = [False] + ([True] if conditioned_wanted(exp, cfg) else [])
    for conditioned in kinds:
        kind = "conditioned" if conditioned else "components"
        networks, stages, first_starts = {}, {}, {}
        for j in exp.graph.agents:
            start = time.perf_counter()
            first_starts[j] = starts_for(exp, cfg, j, references)
            networks[j], history = train_subsystem(exp, cfg, j, run_dir, board, conditioned, first_starts[j], episode_starts(exp, cfg, j))
            stages[j] = [(history, time.perf_counter() - start)]

        def train(j, starts, closed_loop_starts, network, team_round, conditioned=conditioned, stages=stages):
            start, offset = time.perf_counter(), sum(len(h.loss) for h, _ in stages[j])
            out = train_subsystem(exp, cfg, j, run_dir, board, conditioned, starts, closed_loop_starts, network, team_round, offset)
            stages[j].append((out[1], time.perf_counter() - start))
            return out

        if team_rounds_wanted(cfg):
            rounds = team_rounds(exp, cfg, networks, conditioned, first_starts, train, board, kind)
            team[kind] = {"success": rounds["success"], "seconds": rounds["seconds"]}
        for j in exp.graph.agents:
            tag = f"{'conditioned_' if conditioned else ''}subsystem_{j}"
            network, (history, _), last = networks[j], stages[j][0], stages[j][-1][0]
            histories[tag] = [v for h, _ in stages[j] for v in h.loss]
            entry = {
                "train_s": sum(h.seconds for h, _ in stages[j]), "wall_s": sum(w for _, w in stages[j]), "steps": len(history.loss),
                "relative_entropy_steps": len(history.relative_entropy),
                # The final network's: the last 20 steps of its last stage (the first training or the last team round).
                **stage_summary(last),
                "team_rounds": [{"steps": len(h.loss), "relative_entropy_steps": len(h.relative_entropy), "train_s": h.seconds,
                                 **stage_summary(h)} for h, _ in stages[j][1:]],
                "value_scale": network.value_scale.item(),
                "checkpoint": str(checkpoint_path(run_dir, j, conditioned, len(stages[j]) - 1)),
            }
            if not conditioned:
                validation = along_reference(exp, network, j, references)
                entry.update({k: validation[k] for k in ("V_rel_rms", "control_rel_l2")})
                figure = value_along_path(references[0].times[:-1].tolist(), validation["V_learned"], validation["V_sampled"],
                                          f"subsystem {j}: learned V vs path-integral −λ log Ẑ along each component's run")
                figures.append(save_figure(figure, run_dir / "figures" / f"value_{tag}.png"))
                board.figure(f"value/{tag}", figure)
            subsystems[tag] = entry
    if team:
        figure = success_by_round({kind: t["success"] for kind, t in team.items()},
                                  f"{cfg.name}: team success on each round's team runs (one line per task or target)")
        figures.append(save_figure(figure, run_dir / "figures" / "team_success.png"))
        board.figure("summary/team_success", figure)
    figure = loss_curves(histories, f"{cfg.name}: path loss / value scale²")
    figures.append(save_figure(figure, run_dir / "figures" / "losses.png"))
    board.figure("summary/losses", figure)
    results = {
        "subsystems": subsystems,
        "conditioned": kinds[-1],
        # Per kind: each round's team success per task (or drawn target) before its training, and after the last.
        "team": team,
        "reference": {"episodes": cfg.learned.starts.reference_episodes, "seconds": watch.seconds["reference_s"]},
        "timings": {"reference_s": watch.seconds["reference_s"], "train_s": sum(e["train_s"] for e in subsystems.values())},
        "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
    }
    board.scalars({f"final_loss/{tag}": e["final_loss"] for tag, e in subsystems.items()})
    board.scalars({f"validation/{tag}/V_rel_rms/task_{f + 1}": v for tag, e in subsystems.items() for f, v in enumerate(e.get("V_rel_rms", []))})
    board.close()
    results_path = write_results(run_dir, results)
    report(results, results_path, figures, board.log_dir, run_dir)
    return results


def report(results: dict, results_path: Path, figures: list[Path], log_dir: Path, run_dir: Path) -> None:
    for tag, e in results["subsystems"].items():
        valid = ""
        if "V_rel_rms" in e:
            valid = (f", V vs sampled (rel. RMS) {', '.join(f'{v:.3f}' for v in e['V_rel_rms'])}, control vs sampled (rel. L2) "
                     f"{', '.join(f'{v:.3f}' for v in e['control_rel_l2'])}")
        print(f"{tag}: {e['steps']} steps in {e['train_s']:.1f} s, final loss {e['final_loss']:.3g}{valid}")
    print_outputs(results_path, figures, log_dir)
    print(f"learned:     {run_dir / 'learned'} (use: python train/continuous.py learned_from={run_dir})")


def hydra_task(cfg: DictConfig) -> float | None:
    """One run into Hydra's output folder; returns ``cfg.objective`` of its results (what a sweeper optimises)."""
    return task_objective(run(cfg, Path(HydraConfig.get().runtime.output_dir), explicit_keys()), cfg.objective)


def main() -> None:
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="desirability")


if __name__ == "__main__":
    main()
