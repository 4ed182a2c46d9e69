"""The paper's continuous multi-UAV examples end to end (docs/continuous_experiment.md; configs/continuous.yaml).

    python train/continuous.py                          # experiment=new_target (paper Example 2)
    python train/continuous.py experiment=final_cost    # paper Example 1
    python train/continuous.py seeds=50 controller.n_rollouts=128 kernels.balanced.precision=0.01
    python train/continuous.py quick=true               # a few seconds: 2 seeds, tiny controller

One run of :func:`torch_lsoc.studies.continuous_study`: every component task in closed loop over
``seeds`` parallel episodes (one batch, the library's ``(E, N, nx)`` team runs); each seed's component runs recorded (saved under
``recordings/``); for every kernel in ``kernels`` the composite computed online from shared
rollouts, and the paper's offline composite driven by the saved recordings alone (no rollouts,
episode e from seed e's recordings, all episodes in one batched replay) under a fresh and under the recorded
plant disturbance, mixing with Theorem 2's weights from the recorded ``log Ẑ`` and with the kernel
weights alone; each component's recordings replayed alone; and the open-loop reference (what
a time-indexed plan can reach under the disturbance at all); with ``learned_from=`` the modes
of learned values (no rollouts). This entry point composes the config, builds the problem,
runs the study and writes ``results.json``, figures
and a tensorboard run into the run directory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import torch
from common.config import (
    ConfigError,
    check_seed,
    config_errors,
    explicit_keys,
    instantiate,
    run_hydra,
    task_objective,
    usable_device,
)
from common.learned import learned_run_config, load_learned
from common.logging import TensorboardRun, print_outputs, run_name, select
from common.plots import mode_bars, plane_trajectories, save_figure, success_grid
from common.results import write_results
from common.rundir import TENSORBOARD_DIR, claimed, identity
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf, open_dict

from torch_lsoc import keep_freed_memory
from torch_lsoc.continuous import (
    ControlNoise,
)
from torch_lsoc.models import UnicycleTeam
from torch_lsoc.studies import ContinuousProblem, NoiseStreams, continuous_study

ENTRY = "continuous"
CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# configs/continuous/ holds this experiment's groups apart from the discrete ones; its experiments
# share configs/experiment/ with the discrete one, so `experiment=new_target` needs no search path.
RECORDINGS_DIR = "recordings"
# quick=true: what the tests and a first look need, whatever the experiment.
QUICK = {"seeds": 2, "duration": 1.0, "controller.n_rollouts": 8, "controller.horizon": 3}
HPARAMS = (
    "seeds", "seed", "duration", "radius", "dtype", "controller.n_rollouts", "controller.horizon", "controller.dt",
    "controller.lam", "controller.noise_sigma", "kernels.identity.precision", "kernels.balanced.precision",
    "tasks.new", "tasks.components",
)  # fmt: skip


# UnicycleTeam's arguments and the config keys they come from: its refusals name the key.
TEAM_KEYS = {"starts": "tasks.starts", "goal": "tasks.goal", "component_targets": "tasks.components",
             "new_target": "tasks.new", "pairs": "cost.pairs"}


class DType(Enum):
    float32 = "float32"
    float64 = "float64"


@dataclass
class TasksConfig:
    # list[Any], not list[list[float]]: OmegaConf refuses whole numbers inside nested float lists
    # ([[30, 20], ...]); build() makes them tensors of the run's dtype and checks their shapes.
    starts: list[Any] = MISSING  # [[x, y, v, φ], ...] one per agent
    goal: list[float] = MISSING  # the running cost's goal g, shared by every task
    components: list[Any] = MISSING  # [[x, y], ...] component f's target (every agent)
    new: list[float] = MISSING  # the new task's target (every agent)
    final_cost: Any = MISSING  # partial DistanceFinalCost(scale, offset, bonus): targets filled in


@dataclass
class CostConfig:
    goal: Any = MISSING  # partial GoalDistanceCost(weights): members, goal and offsets filled in
    pair: Any = MISSING  # partial PairDistanceCost(weights)
    pairs: Any = MISSING  # [[j, k], ...] the agent pairs with a distance cost


@dataclass
class ContinuousConfig:
    """Schema of configs/continuous.yaml; graph, dynamics, cost terms, controller and kernels are `_target_` nodes."""

    name: str = MISSING
    graph: Any = MISSING
    dynamics: Any = MISSING
    cost: CostConfig = field(default_factory=CostConfig)
    controller: Any = MISSING  # partial subsystem_controllers(n_rollouts, horizon, dt, lam, noise_sigma)
    kernels: Any = MISSING  # {name: partial kernel_log_weights(precision)}
    tasks: TasksConfig = field(default_factory=TasksConfig)
    duration: float = 20.0  # episode length t_f (s): the tasks' fixed final time
    seeds: int = 20  # episodes per mode (parallel in the sampled modes)
    seed: int = 0  # plant disturbance and controller noise streams
    disturbance: list[float] = field(default_factory=lambda: [0.05, 0.025])  # the plant's (σ, ν)
    radius: float = 2.5  # success: every agent within this of its target at t_f
    # Every tensor of the run is made on this device; its random streams too (torch.Generator(device)),
    # so a run on another device draws other noise than the CPU's.
    device: str = "cpu"
    dtype: DType = DType.float64
    quick: bool = False  # shrink to QUICK (tests, a first look)
    progress: bool = True
    learned_from: str | None = None  # a train/desirability.py run: add the modes of its learned values
    sampled: bool = True  # the path-integral modes (false with learned_from: no rollouts at all)
    # The number the task returns (an Optuna sweep maximises it): a dotted results.json key, `*`
    # summing over a level (common.results.objective); by default the balanced online composite's success.
    objective: str = "modes.online_composite_balanced.success_rate"


ConfigStore.instance().store(name="continuous_schema", node=ContinuousConfig)


def shrink(cfg: DictConfig, explicit=(), quick: dict | None = None) -> DictConfig:
    """``cfg`` with ``quick`` (default :data:`QUICK`) applied when ``cfg.quick``; a key of it also given
    explicitly (``explicit``: the overridden keys) is a :class:`ConfigError`, not silently replaced."""
    QUICK = globals()["QUICK"] if quick is None else quick
    if cfg.quick:
        clash = [k for k in QUICK if k in set(explicit)]
        if clash:
            given = ", ".join(f"{k}={OmegaConf.select(cfg, k)}" for k in clash)
            sets = ", ".join(f"{k}={QUICK[k]}" for k in clash)
            raise ConfigError(f"quick: quick=true sets {sets}, and you also gave {given}: drop quick=true or those overrides")
        cfg = cfg.copy()
        with open_dict(cfg):
            for key, value in QUICK.items():
                parent = key.rpartition(".")[0]
                if parent and OmegaConf.select(cfg, parent) is None:
                    continue  # a stage set to null is off: shrinking it would make a partial one of quick's keys
                OmegaConf.update(cfg, key, value)
    return cfg


def _positive(cfg: DictConfig, key: str) -> float:
    value = OmegaConf.select(cfg, key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
        raise ConfigError(f"{key} must be positive and finite, got {value}")
    return value


def build(cfg: DictConfig) -> ContinuousProblem:
    """Instantiate and validate the configuration; raises :class:`ConfigError` naming the key."""
    device, dtype = usable_device(cfg.device), getattr(torch, cfg.dtype.value)
    graph = instantiate(cfg.graph, "graph")
    dynamics = instantiate(cfg.dynamics, "dynamics")
    tasks = OmegaConf.to_container(cfg.tasks)
    points = {}
    for key in ("starts", "components", "new", "goal"):
        with config_errors(f"tasks.{key}"):
            points[key] = torch.tensor(tasks[key], dtype=dtype, device=device)
    for key in ("duration", "seeds", "radius", "controller.dt"):
        _positive(cfg, key)
    # The largest seed the run derives: the last fresh episode's (its stream has the largest stride).
    last = cfg.seeds - 1
    check_seed(cfg.seed, {f"fresh_episode stream (index {last})": NoiseStreams(cfg.seed).seed_of("fresh_episode", last)})
    final_cost = instantiate(cfg.tasks.final_cost, "tasks.final_cost")
    controllers = instantiate(cfg.controller, "controller")
    for key in ("horizon", "n_rollouts"):
        value = controllers.keywords.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"controller.{key} must be a positive integer, got {value!r}")
    disturbance = torch.tensor(list(cfg.disturbance), dtype=dtype, device=device)
    if disturbance.shape != (dynamics.nu,) or not bool(torch.isfinite(disturbance).all()) or bool((disturbance < 0).any()):
        raise ConfigError(
            f"disturbance must be the plant's noise on each of the {dynamics.nu} control channels, finite and >= 0 "
            f"(e.g. [0.05, 0.025]), got {list(cfg.disturbance)}"
        )
    with config_errors("controller"):
        noise = ControlNoise(torch.tensor(controllers.keywords["noise_sigma"], dtype=dtype, device=device), controllers.keywords.get("lam", 1.0))
    dt = float(controllers.keywords["dt"])
    n_steps = round(cfg.duration / dt)
    if n_steps < 1 or abs(n_steps * dt - cfg.duration) > 1e-9 * cfg.duration:
        raise ConfigError(f"duration must be a positive multiple of controller.dt = {dt}, got {cfg.duration}")
    goal_term, pair_term = instantiate(cfg.cost.goal, "cost.goal"), instantiate(cfg.cost.pair, "cost.pair")
    with config_errors("cost, tasks", TEAM_KEYS):
        team = UnicycleTeam.build(graph, points["starts"], points["goal"], points["components"], pairs=cfg.cost.pairs,
                                  goal_term=goal_term, pair_term=pair_term, final_cost=final_cost)
    new = points["new"]
    log_weights = {}
    for name, node in cfg.kernels.items():
        kernel = instantiate(node, f"kernels.{name}")
        with config_errors(f"kernels.{name}", TEAM_KEYS):
            log_weights[name] = team.kernel_log_weights(kernel, new)
    exp = ContinuousProblem(team, dynamics, controllers, new, log_weights, noise, disturbance, dt, n_steps, float(cfg.duration))
    with config_errors("controller"):  # every controller built once: whatever the library refuses, refused now
        exp.build_controllers()
    return exp


def run(cfg: DictConfig, run_dir: Path, explicit=()) -> dict:
    """One run of the experiment into ``run_dir``; returns what it writes to ``results.json``.

    ``explicit``: the keys given on the command line (``quick=true`` refuses to replace them).
    Everything is checked before ``run_dir`` is claimed (common/rundir.py) and written to;
    ``results.json`` is written last.
    """
    ours = identity(ENTRY, cfg)
    cfg = shrink(cfg, explicit)
    exp = build(cfg)
    learned = load_learned_values(exp, cfg)
    with claimed(Path(run_dir), ours):
        return experiment(exp, cfg, Path(run_dir), learned)


def load_learned_values(exp: ContinuousProblem, cfg: DictConfig) -> dict | None:
    """The learned values of ``cfg.learned_from`` (checked to belong to this problem), or ``None``."""
    if cfg.learned_from is None:
        if not cfg.sampled:
            raise ConfigError("sampled: sampled=false leaves no mode to run without learned_from=RUN_DIR")
        return None
    run_dir = Path(cfg.learned_from)
    config = learned_run_config(run_dir)
    box = config["learned"]["conditioned"]
    return {"networks": load_learned(run_dir, exp), "conditioned": load_learned(run_dir, exp, conditioned=True),
            "box": (box["low"], box["high"])}


def experiment(exp: ContinuousProblem, cfg: DictConfig, run_dir: Path, learned: dict | None = None) -> dict:
    """The run itself, in its claimed ``run_dir``: the study, then its figures, tensorboard and results.json."""
    board = TensorboardRun(run_dir / TENSORBOARD_DIR / run_name(cfg.name, cfg.seed))
    study = continuous_study(exp, episodes=cfg.seeds, radius=cfg.radius, streams=NoiseStreams(cfg.seed, exp.starts.device),
                             recordings_dir=run_dir / RECORDINGS_DIR, sampled=cfg.sampled, learned=learned,
                             progress=cfg.progress)  # fmt: skip
    results = study.as_dict(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    modes = results["modes"]
    figures = write_figures(exp, cfg, run_dir, board, study.trajectories, study.targets, modes)
    if study.conditioned_grid is not None:
        figures.append(write_grid_figure(cfg, run_dir, board, study.conditioned_grid, exp))
    figures.append(write_success_figure(cfg, run_dir, board, modes, results["open_loop_reference"]["new"]["along_track_bound"]))
    log_results(board, results)
    board.close()
    # Last: a run killed before this line leaves no results.json, so it does not look finished.
    results_path = write_results(run_dir, results)
    report(results, results_path, figures, board.log_dir)
    return results


def write_figures(exp: ContinuousProblem, cfg, run_dir: Path, board: TensorboardRun, trajectories, targets_of, modes) -> list[Path]:
    """Seed 0's trajectories of every mode, with the tolerance circle around the new target for composites."""
    figures = []
    for name, traj in trajectories.items():
        positions = traj.states[:, 0, :, :2].cpu().numpy()
        paths = {a: positions[:, a - 1] for a in exp.graph.agents}
        targets = {a: targets_of[name][a - 1].tolist() for a in exp.graph.agents}
        circles = [exp.new_target.tolist()] if modes[name]["task"] == "new" else []
        title = f"{name.replace('_', ' ')}: seed 0 (success {modes[name]['success_rate']:.0%} of {cfg.seeds})"
        figure = plane_trajectories(paths, targets, circles, cfg.radius, title)
        figures.append(save_figure(figure, run_dir / "figures" / f"{name}.png"))
        board.figure(f"trajectories/{name}", figure)
    return figures


def write_grid_figure(cfg, run_dir: Path, board: TensorboardRun, grid: dict, exp: ContinuousProblem) -> Path:
    """The target-conditioned value's success at a grid of targets it was not trained on."""
    figure = success_grid(grid["x"], grid["y"], grid["success_rate"], exp.component_targets.tolist(), exp.new_target.tolist(),
                          f"{cfg.name}: learned target-conditioned value, success over {cfg.seeds} seeds per target")
    path = save_figure(figure, run_dir / "figures" / "learned_conditioned_grid.png")
    board.figure("summary/learned_conditioned_grid", figure)
    return path


def write_success_figure(cfg, run_dir: Path, board: TensorboardRun, modes: dict, bound: float) -> Path:
    """Every mode's success rate in one bar chart, with the open-loop bound for a fresh disturbance."""
    figure = mode_bars(
        {name: m["success_rate"] for name, m in modes.items()}, f"success rate over {cfg.seeds} seeds",
        {f"open-loop replay bound, fresh disturbance ({bound:.2f})": bound}, f"{cfg.name}: every agent within {cfg.radius} of its target",
        xlim=(0.0, 1.02),
    )  # fmt: skip
    path = save_figure(figure, run_dir / "figures" / "success_rates.png")
    board.figure("summary/success_rates", figure)
    return path


def log_results(board: TensorboardRun, results: dict) -> None:
    scalars = {}
    for kernel, per_subsystem in results["weights"].items():
        for j, ws in per_subsystem.items():
            scalars.update({f"weights/{kernel}/subsystem_{j}/component_{f + 1}": w for f, w in enumerate(ws)})
    for name, m in results["modes"].items():
        for key in ("success_rate", "total_cost", "mean_ess", "rollouts_per_s", "time_s"):
            if m[key] is not None:
                scalars[f"perf/{name}/{key}"] = m[key]
        scalars.update({f"error/{name}/agent_{a}": v for a, v in m["terminal_error"].items()})
    for name, ref in results["open_loop_reference"].items():
        scalars.update({f"open_loop/{name}/{key}": ref[key] for key in ("straight_line_success", "along_track_bound")})
    board.scalars(scalars)
    metrics = {k: v for k, v in scalars.items() if k.endswith("/success_rate") or k.startswith("weights/")}
    board.hparams(select(results["config"], HPARAMS), metrics)


def report(results: dict, results_path: Path, figures: list[Path], log_dir: Path) -> None:
    for kernel, per_subsystem in results["weights"].items():
        print(
            f"weights ({kernel}): "
            + "; ".join(f"subsystem {j} ({', '.join(f'{w:.3g}' for w in ws)})" for j, ws in per_subsystem.items())
        )
    width = max(map(len, results["modes"]))
    for name, m in results["modes"].items():
        errors = ", ".join(f"{v:.2f}" for v in m["terminal_error"].values())
        ess = "-" if m["mean_ess"] is None else f"{m['mean_ess']:.1f}"
        rate = "-" if m["rollouts_per_s"] is None else f"{m['rollouts_per_s']:.3g}"
        print(
            f"{name:>{width}}: success {m['success_rate']:.2f} of {m['seeds']}, terminal error per agent ({errors}), "
            f"cost {m['total_cost']:.1f}, ESS {ess}, rollouts/s {rate}, {m['time_s']:.1f} s"
        )
        for j, mix in m.get("mixing", {}).items() if m.get("offline_weights") == "recorded_log_z" else ():
            print(
                f"{'':>{width + 2}}recorded mixing, subsystem {j}: mean W ({', '.join(f'{w:.2f}' for w in mix['mean_weights'])}), "
                f"dominant component changes {mix['dominant_switches_per_episode']:.1f} times per episode"
            )
    for name, ref in results["open_loop_reference"].items():
        print(
            f"open-loop reference, {name} targets: straight-line plan under the disturbance alone succeeds in "
            f"{ref['straight_line_success']:.2f}; along-track error s.d. {ref['along_track_sd']:.2f}, "
            f"all agents' along-track errors inside the radius {ref['along_track_bound']:.2f}"
        )
    print_outputs(results_path, figures, log_dir)


def hydra_task(cfg: DictConfig) -> float | None:
    """One run into Hydra's output folder; returns ``cfg.objective`` of its results (what a sweeper optimises)."""
    return task_objective(run(cfg, Path(HydraConfig.get().runtime.output_dir), explicit_keys()), cfg.objective)


def main() -> None:
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="continuous")


if __name__ == "__main__":
    keep_freed_memory()  # rollouts' and training passes' temporaries reused, not faulted in again
    main()
