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
from common.learned import checkpoint_path, subsystem_models, target_family
from common.logging import TensorboardRun, print_outputs, run_name
from common.plots import loss_curves, save_figure, value_along_path
from common.results import write_results
from common.rundir import claimed, identity
from common.streams import stream
from common.timing import Stopwatch
from continuous import CONFIGS, ContinuousConfig, Experiment, build, shrink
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

ENTRY = "desirability"
SEARCH_PATH = f"hydra.searchpath=[file://{CONFIGS / 'continuous'}]"
# quick=true: a few seconds, whatever the experiment (tests, a first look).
QUICK = {"seeds": 2, "duration": 1.0, "controller.n_rollouts": 8, "controller.horizon": 3,
         "learned.training.steps": 8, "learned.training.paths": 16, "learned.training.checkpoint_every": 4,
         "learned.starts.reference_episodes": 1, "learned.network.width": 16, "learned.training.dt": 0.2,
         "learned.training.relative_entropy_steps": 4, "learned.training.relative_entropy_paths": 16}
REGION_SAMPLES = 4096


@dataclass
class DesirabilityConfig(ContinuousConfig):
    """Schema of configs/desirability.yaml: the continuous experiment's problem plus ``learned``."""

    learned: Any = MISSING  # {network, training (TrainingConfig node), starts, region, conditioned}
    objective: str = "subsystems.*.final_loss"  # what the task returns: the final training losses, summed


ConfigStore.instance().store(name="desirability_schema", node=DesirabilityConfig)


def reference_runs(exp: Experiment, cfg: DictConfig, episodes: int) -> list[TeamTrajectory]:
    """``episodes`` path-integral runs of every component task (the continuous experiment's controller)."""
    x0 = exp.starts.expand(episodes, *exp.starts.shape).clone()
    runs = []
    for f in range(exp.n_tasks):
        controllers = exp.controllers(
            exp.graph, exp.dynamics, exp.running, exp.final, final_time=cfg.duration, noise_sigma=torch.diagonal(exp.noise.sigma),
            lam=exp.noise.lam, generator=stream(7000 + 1000 * cfg.seed + f, exp.starts.device), task=f)
        runs.append(run_team(exp.graph, exp.dynamics, controllers, x0, dt=exp.dt, n_steps=exp.n_steps, disturbance=exp.disturbance,
                             generator=stream(8000 + 1000 * cfg.seed + f, exp.starts.device)))
    return runs


def member_pattern(values, n_members: int, like: Tensor, key: str) -> Tensor:
    """A per-member pattern of state values repeated over the members of a subsystem."""
    out = torch.tensor(list(values), dtype=like.dtype, device=like.device)
    if out.shape != (like.shape[-1] // n_members,):
        raise ConfigError(f"{key} must give one value per member state coordinate ({like.shape[-1] // n_members}), got {list(values)}")
    return out.repeat(n_members)


def episode_starts(exp: Experiment, cfg: DictConfig, j: int) -> GaussianStarts:
    """Subsystem ``j``'s members at the episode's start, perturbed by ``learned.starts.start_noise``, at ``t = 0``:
    where the closed loop of the experiment starts (and the relative-entropy phase's paths)."""
    members = exp.graph.subsystems()[j]
    start = exp.starts[[a - 1 for a in members]].flatten()
    return GaussianStarts(start, member_pattern(cfg.learned.starts.start_noise, len(members), start, "learned.starts.start_noise"))


def starts_for(exp: Experiment, cfg: DictConfig, j: int, references: list[TeamTrajectory]):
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


def region_box(exp: Experiment, cfg: DictConfig, j: int, latest: float = 0.0) -> BoxStarts:
    """The configured region box, repeated over the members of subsystem ``j``, with start times in ``[0, latest]``."""
    M = len(exp.graph.subsystems()[j])
    like = exp.starts.new_empty(M * exp.dynamics.nx)
    low = member_pattern(cfg.learned.region.low, M, like, "learned.region.low")
    high = member_pattern(cfg.learned.region.high, M, like, "learned.region.high")
    if not 0 <= latest < cfg.duration:
        raise ConfigError(f"learned.starts.region_latest must be in [0, 1) (a share of the duration), got {latest / cfg.duration}")
    with config_errors("learned.region"):
        return BoxStarts(low, high, latest=latest, dtype=like.dtype, device=like.device)


def region_states(exp: Experiment, cfg: DictConfig, j: int) -> Tensor:
    """States uniform in the configured region box, repeated over the members: the normalisation."""
    return region_box(exp, cfg, j).sample(REGION_SAMPLES, stream(0, exp.starts.device))[0]


def conditioned_wanted(exp: Experiment, cfg: DictConfig) -> bool:
    """A target-conditioned network is trained where it is asked for and the tasks differ in their targets."""
    targets_differ = exp.component_targets.unique(dim=0).shape[0] > 1
    return bool(cfg.learned.conditioned.enabled) and targets_differ and all(target_family(f) is not None for f in exp.final.values())


def train_subsystem(exp, cfg, j, references, run_dir, board, conditioned: bool):
    """Train (or resume) subsystem ``j``'s network; ``(network, history)``."""
    dynamics, noise = subsystem_models(exp.graph, exp.dynamics, exp.noise)[j]
    net_cfg = OmegaConf.to_container(cfg.learned.network)
    probe = exp.starts.new_ones(1, dynamics.nx)
    kind, final = (ConditionedValueNetwork, target_family(exp.final[j])) if conditioned else (ValueNetwork, exp.final[j])
    torch.manual_seed(cfg.learned.training.seed + 100 * j + (50 if conditioned else 0))
    with config_errors("learned.network"):
        network = kind(final, lam=exp.noise.lam, t_final=cfg.duration, actuated=actuated_coordinates(dynamics, probe),
                       dtype=exp.starts.dtype, device=exp.starts.device, **net_cfg)
    with config_errors("learned.training"):
        training = instantiate(cfg.learned.training, "learned.training")
    tasks = None
    if conditioned:
        c = cfg.learned.conditioned
        with config_errors("learned.conditioned"):
            tasks = BoxTasks(c.low, c.high, repeat=len(exp.graph.subsystems()[j]), dtype=exp.starts.dtype, device=exp.starts.device)
    tag = f"{'conditioned_' if conditioned else ''}subsystem_{j}"

    def log(step: int, record: dict) -> None:
        board.scalars({f"loss/{tag}": record["loss"], f"lr/{tag}": record["lr"], f"grad_norm/{tag}": record["grad_norm"],
                       **{f"loss/{tag}/task_{f + 1}": v for f, v in enumerate(record["per_task"])},
                       **({f"relative_entropy/{tag}": record["relative_entropy"]} if "relative_entropy" in record else {})}, step)

    with config_errors("learned"):
        trainer = ValueTrainer(network, dynamics, noise, exp.running[j], starts_for(exp, cfg, j, references), training, tasks=tasks,
                               normalise_from=region_states(exp, cfg, j), closed_loop_starts=episode_starts(exp, cfg, j), checkpoint=checkpoint_path(run_dir, j, conditioned),
                               callback=log)
    print(f"training {tag} ({training.steps} steps, then {training.relative_entropy_steps} relative-entropy steps)", file=sys.stderr, flush=True)
    try:
        history = trainer.train(progress=cfg.progress)
    except TrainingDiverged as err:
        raise ConfigError(f"learned.training: {tag}: {err}") from None
    return network, history


def along_reference(exp: Experiment, network, j: int, references: list[TeamTrajectory]) -> dict:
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
    with claimed(Path(run_dir), ours):
        return train_all(exp, cfg, Path(run_dir))


def train_all(exp: Experiment, cfg: DictConfig, run_dir: Path) -> dict:
    board = TensorboardRun(run_dir / "tensorboard" / run_name(f"{ENTRY}_{cfg.name}", cfg.seed))
    watch = Stopwatch()
    with watch("reference_s"):
        references = reference_runs(exp, cfg, cfg.learned.starts.reference_episodes)
    subsystems, figures, histories = {}, [], {}
    kinds = [False] + ([True] if conditioned_wanted(exp, cfg) else [])
    for conditioned in kinds:
        for j in exp.graph.agents:
            tag = f"{'conditioned_' if conditioned else ''}subsystem_{j}"
            start = time.perf_counter()
            network, history = train_subsystem(exp, cfg, j, references, run_dir, board, conditioned)
            wall = time.perf_counter() - start
            histories[tag] = history
            entry = {
                "train_s": history.seconds, "wall_s": wall, "steps": len(history.loss),
                "final_loss": sum(history.loss[-20:]) / len(history.loss[-20:]),
                "final_loss_per_task": [sum(v) / len(history.per_task[-20:]) for v in zip(*history.per_task[-20:], strict=True)],
                "relative_entropy_steps": len(history.relative_entropy),
                # The closed loop's mean cost over the value scale, last 20 steps of the second phase.
                "final_relative_entropy": (sum(history.relative_entropy[-20:]) / len(history.relative_entropy[-20:])
                                           if history.relative_entropy else None),
                "value_scale": network.value_scale.item(), "checkpoint": str(checkpoint_path(run_dir, j, conditioned)),
            }
            if not conditioned:
                validation = along_reference(exp, network, j, references)
                entry.update({k: validation[k] for k in ("V_rel_rms", "control_rel_l2")})
                figure = value_along_path(references[0].times[:-1].tolist(), validation["V_learned"], validation["V_sampled"],
                                          f"subsystem {j}: learned V vs path-integral −λ log Ẑ along each component's run")
                figures.append(save_figure(figure, run_dir / "figures" / f"value_{tag}.png"))
                board.figure(f"value/{tag}", figure)
            subsystems[tag] = entry
    figure = loss_curves({tag: h.loss for tag, h in histories.items()}, f"{cfg.name}: path loss / value scale²")
    figures.append(save_figure(figure, run_dir / "figures" / "losses.png"))
    board.figure("summary/losses", figure)
    results = {
        "subsystems": subsystems,
        "conditioned": kinds[-1],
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
    sys.argv.append(SEARCH_PATH)  # last: Hydra's flags (-m, --cfg) may only precede the overrides
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="desirability")


if __name__ == "__main__":
    main()
