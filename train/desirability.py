"""Learned desirabilities of the paper's continuous examples (configs/desirability.yaml).

    python train/desirability.py                          # experiment=new_target (paper Example 2)
    python train/desirability.py experiment=final_cost    # paper Example 1
    python train/desirability.py learned.training.steps=3000 learned.network.width=256
    python train/continuous.py learned_from=RUN_DIR       # the closed-loop modes of the learned values

One run of :func:`torch_lsoc.studies.learned_training_study`: a few path-integral episodes of
every component task (the reference: the sampled ``V = −λ log Ẑ`` the learned one is compared
with, and where a share of the training paths may start, ``learned.starts``); then per
subsystem ``j`` one :class:`~torch_lsoc.continuous.learned.ValueNetwork` with a head per
component task, trained on the path loss from the library's own rollouts, and (where the tasks
differ in their targets only) one target-conditioned network trained over a box of targets;
then ``learned.team.rounds`` rounds on the team's own closed loop. This entry point composes
the config, builds the problem and the training's settings, runs the study and writes the checkpoints under ``learned/``, ``results.json`` (training time, final losses,
validation errors), figures (loss curves; learned vs sampled ``V`` along a component trajectory)
and a tensorboard run (losses, learning rate, gradient norm, per task). A run killed part way and
started again with the same configuration and ``hydra.run.dir`` resumes from its checkpoints.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from common.config import ConfigError, check_seed, config_errors, explicit_keys, instantiate, run_hydra, task_objective
from common.learned import LEARNED_DIR
from common.logging import TensorboardRun, print_outputs, run_name
from common.plots import loss_curves, save_figure, success_by_round, team_closed_loop_costs, value_along_path
from common.results import write_results
from common.rundir import TENSORBOARD_DIR, claimed, identity
from continuous import CONFIGS, ContinuousConfig, build, shrink
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf

from torch_lsoc import keep_freed_memory
from torch_lsoc.continuous.learned import TrainingDiverged
from torch_lsoc.studies import (
    ContinuousProblem,
    LearnedTraining,
    LearnedTrainingResult,
    NoiseStreams,
    TeamClosedLoop,
    TeamRounds,
    TrainingHooks,
    TrainingStarts,
    learned_training_study,
)

ENTRY = "desirability"
# quick=true: a few seconds, whatever the experiment (tests, a first look).
QUICK = {"seeds": 2, "duration": 1.0, "controller.n_rollouts": 8, "controller.horizon": 3,
         "learned.training.steps": 8, "learned.training.paths": 16, "learned.training.checkpoint_every": 4,
         "learned.starts.reference_episodes": 1, "learned.network.width": 16, "learned.training.dt": 0.2,
         "learned.training.relative_entropy_steps": 4, "learned.training.relative_entropy_paths": 16,
         "learned.team.rounds": 1, "learned.team.episodes": 2, "learned.team.targets": 2, "learned.team.steps": 4,
         "learned.team.relative_entropy_steps": 4, "learned.team_closed_loop.steps": 3, "learned.team_closed_loop.paths": 8}


@dataclass
class LearnedConfig:
    """configs/continuous/learned/: the training's settings (their keys checked by :func:`training_spec`)."""

    network: Any = MISSING  # ValueNetwork's keywords
    training: Any = MISSING  # a TrainingConfig node
    starts: Any = MISSING  # TrainingStarts
    region: Any = MISSING  # {low, high}
    conditioned: Any = MISSING  # {enabled, low, high}
    team: Any = None  # TeamRounds less radius; None: no team rounds
    team_closed_loop: Any = None  # TeamClosedLoop; None: no last stage


@dataclass
class DesirabilityConfig(ContinuousConfig):
    """Schema of configs/desirability.yaml: the continuous experiment's problem plus ``learned``."""

    learned: LearnedConfig = field(default_factory=LearnedConfig)
    objective: str = "subsystems.*.final_loss"  # what the task returns: the final training losses, summed


ConfigStore.instance().store(name="desirability_schema", node=DesirabilityConfig)


def training_spec(exp: ContinuousProblem, cfg: DictConfig) -> LearnedTraining:
    """``cfg.learned`` as the study's settings, checked against the problem; a :class:`ConfigError` names the key."""
    if not exp.graph.subsystems():
        raise ConfigError("graph: no subsystems")
    learned = OmegaConf.to_container(cfg.learned, resolve=True)
    with config_errors("learned.training"):
        training = instantiate(cfg.learned.training, "learned.training")
    # The networks' seeds are it plus small offsets, which torch's 64-bit seeds leave room for.
    check_seed(training.seed, key="learned.training.seed")
    team, conditioned, closed_loop = learned.get("team"), learned["conditioned"], learned.get("team_closed_loop")
    _known_keys(learned["region"], {"low", "high"}, "learned.region")
    _known_keys(conditioned, {"enabled", "low", "high"}, "learned.conditioned")
    with config_errors("learned."):
        spec = LearnedTraining(
            network=learned["network"], training=training,
            starts=TrainingStarts(**_known_keys(learned["starts"], TrainingStarts, "learned.starts")),
            region=(learned["region"]["low"], learned["region"]["high"]),
            conditioned=(conditioned["low"], conditioned["high"]) if conditioned["enabled"] else None,
            team=None if team is None else TeamRounds(**_known_keys(team, TeamRounds, "learned.team", {"radius"}), radius=cfg.radius),
            team_closed_loop=None if closed_loop is None else TeamClosedLoop(**_known_keys(closed_loop, TeamClosedLoop, "learned.team_closed_loop")),
        )  # fmt: skip
        spec.check(exp)  # also builds one subsystem's trainer: what it refuses, before any work
    return spec


def _known_keys(values: dict, known, key: str, set_here=frozenset()) -> dict:
    """``values`` when it holds exactly the ``known`` keys (a dataclass's fields less ``set_here``), else a :class:`ConfigError`."""
    names = {f.name for f in fields(known)} - set(set_here) if isinstance(known, type) else set(known)
    unknown, missing = sorted(set(values) - names), sorted(names - set(values))
    if unknown or missing:
        raise ConfigError(f"{key} must have the keys {sorted(names)}: unknown {unknown}, missing {missing}")
    return values


def run(cfg: DictConfig, run_dir: Path, explicit=()) -> dict:
    """One run into ``run_dir`` (claimed after every check); ``results.json`` is written last."""
    ours = identity(ENTRY, cfg)
    cfg = shrink(cfg, explicit, QUICK)
    exp = build(cfg)
    spec = training_spec(exp, cfg)
    # Resumable: a run started again continues its checkpoints, and its tensorboard run, whose
    # steps after the last checkpoint this attempt logs again (tensorboard keeps a step's latest value).
    with claimed(Path(run_dir), ours, resumable=True):
        return train_all(exp, spec, cfg, Path(run_dir))


def board_hooks(board: TensorboardRun) -> TrainingHooks:
    """Every step's losses, learning rate and gradient norm and every round's team success to tensorboard."""

    def step(tag: str, step: int, record: dict) -> None:
        board.scalars({f"loss/{tag}": record["loss"], f"lr/{tag}": record["lr"], f"grad_norm/{tag}": record["grad_norm"],
                       **{f"loss/{tag}/task_{f + 1}": v for f, v in enumerate(record["per_task"])},
                       **({f"relative_entropy/{tag}": record["relative_entropy"]} if "relative_entropy" in record else {})},
                      step)  # fmt: skip

    def started(tag: str, team_round: int, training) -> None:
        stage = f" (team round {team_round})" if team_round else ""
        print(f"training {tag}{stage} ({training.steps} steps, then {training.relative_entropy_steps} relative-entropy steps)",
              file=sys.stderr, flush=True)

    def team_success(kind: str, index: int, success: list[float]) -> None:
        board.scalars({f"team_success/{kind}/run_{k + 1}": v for k, v in enumerate(success)}, index)

    def closed_loop(kind: str, step: int, record: dict) -> None:
        board.scalars({f"team_closed_loop/{kind}/loss": record["loss"], f"team_closed_loop/{kind}/lr": record["lr"],
                       f"team_closed_loop/{kind}/grad_norm": record["grad_norm"],
                       **{f"team_closed_loop/{kind}/cost/subsystem_{j}": v for j, v in record["cost"].items()},
                       **{f"team_closed_loop/{kind}/path_loss/subsystem_{j}": v for j, v in record["residual"].items()}}, step)  # fmt: skip

    return TrainingHooks(started=started, step=step, team_success=team_success, closed_loop=closed_loop)


def train_all(exp: ContinuousProblem, spec: LearnedTraining, cfg: DictConfig, run_dir: Path) -> dict:
    """The run itself, in its claimed ``run_dir``: the study, then its figures, tensorboard and results.json."""
    board = TensorboardRun(run_dir / TENSORBOARD_DIR / run_name(f"{ENTRY}_{cfg.name}", cfg.seed))
    try:
        study = learned_training_study(exp, spec, streams=NoiseStreams(cfg.seed, exp.starts.device), folder=run_dir / LEARNED_DIR,
                                       hooks=board_hooks(board), progress=cfg.progress)  # fmt: skip
    except TrainingDiverged as err:
        raise ConfigError(f"learned.training: {err}") from None
    except ValueError as err:  # a checkpoint in the run directory that is not this run's
        raise ConfigError(f"learned: {err}") from None
    results = study.as_dict(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    figures = write_figures(study, cfg, run_dir, board)
    board.scalars({f"final_loss/{tag}": e["final_loss"] for tag, e in results["subsystems"].items()})
    board.scalars({f"validation/{tag}/V_rel_rms/task_{f + 1}": v for tag, e in results["subsystems"].items()
                   for f, v in enumerate(e.get("V_rel_rms", []))})  # fmt: skip
    board.close()
    results_path = write_results(run_dir, results)
    report(results, results_path, figures, board.log_dir, run_dir)
    return results


def write_figures(study: LearnedTrainingResult, cfg: DictConfig, run_dir: Path, board: TensorboardRun) -> list[Path]:
    """Learned against sampled ``V`` per subsystem, the team rounds' success, the loss curves."""
    figures = []
    for tag, along in study.along_reference.items():
        j = tag.rsplit("_", 1)[1]
        figure = value_along_path(study.times, along["V_learned"], along["V_sampled"],
                                  f"subsystem {j}: learned V vs path-integral −λ log Ẑ along each component's run")  # fmt: skip
        figures.append(save_figure(figure, run_dir / "figures" / f"value_{tag}.png"))
        board.figure(f"value/{tag}", figure)
    if study.team:
        figure = success_by_round({kind: t["success"] for kind, t in study.team.items()},
                                  f"{cfg.name}: team success on each round's team runs (one line per task or target)")  # fmt: skip
        figures.append(save_figure(figure, run_dir / "figures" / "team_success.png"))
        board.figure("summary/team_success", figure)
    if study.team_closed_loop:
        figure = team_closed_loop_costs({kind: r["cost"] for kind, r in study.team_closed_loop.items()},
                                        f"{cfg.name}: each subsystem's cost on the team's closed loop")  # fmt: skip
        figures.append(save_figure(figure, run_dir / "figures" / "team_closed_loop.png"))
        board.figure("summary/team_closed_loop", figure)
    figure = loss_curves(study.losses, f"{cfg.name}: path loss / value scale²")
    figures.append(save_figure(figure, run_dir / "figures" / "losses.png"))
    board.figure("summary/losses", figure)
    return figures

def report(results: dict, results_path: Path, figures: list[Path], log_dir: Path, run_dir: Path) -> None:
    for tag, e in results["subsystems"].items():
        valid = ""
        if "V_rel_rms" in e:
            valid = (f", V vs sampled (rel. RMS) {', '.join(f'{v:.3f}' for v in e['V_rel_rms'])}, control vs sampled (rel. L2) "
                     f"{', '.join(f'{v:.3f}' for v in e['control_rel_l2'])}")
        print(f"{tag}: {e['steps']} steps in {e['train_s']:.1f} s, final loss {e['final_loss']:.3g}{valid}")
    print_outputs(results_path, figures, log_dir)
    config = results["config"]  # the closed loop needs this run's problem: its experiment, and quick's duration
    use = f"experiment={config['name']}{' quick=true' if config['quick'] else ''} learned_from={run_dir}"
    print(f"learned:     {run_dir / 'learned'} (use: python train/continuous.py {use})")


def hydra_task(cfg: DictConfig) -> float | None:
    """One run into Hydra's output folder; returns ``cfg.objective`` of its results (what a sweeper optimises)."""
    return task_objective(run(cfg, Path(HydraConfig.get().runtime.output_dir), explicit_keys()), cfg.objective)


def main() -> None:
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="desirability")


if __name__ == "__main__":
    keep_freed_memory()  # a training pass's temporaries reused, not faulted in again (torch_lsoc._allocator)
    main()
