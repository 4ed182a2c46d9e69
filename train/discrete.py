"""The paper's discrete multi-UAV experiment end to end (docs/discrete_experiment.md; configs/discrete.yaml).

    python train/discrete.py                                  # experiment=uav_grid
    python train/discrete.py kernel.precision=[1,4] episodes=200
    python train/discrete.py -m kernel.precision=[1,1],[1,4]  # a sweep; train/summarize.py reads it
    python train/discrete.py compose_from=RUN_DIR 'tasks.new={1:[3,3],2:[2,3],3:[5,5]}'

One run: solves the component tasks of every subsystem (one batched solve each) and its boundary
basis; composes the new task with kernel weights (Theorem 1) and with the basis (exact); re-solves
the new task; checks composition exactness; measures the kernel composite's optimality gap by
exact policy evaluation; simulates team episodes of every policy; writes ``results.json``,
figures, the solved components and a tensorboard run into the run directory. ``compose_from``
takes a run's saved components and basis instead of solving anything.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import torch
from common.config import (
    ConfigError,
    ConfigWarning,
    check_seed,
    config_errors,
    instantiate,
    run_hydra,
    task_objective,
    usable_device,
)
from common.convergence import Convergence
from common.logging import TensorboardRun, print_outputs, run_name, select
from common.memory import check_fits
from common.plots import grid_trajectories, grid_values, save_figure
from common.results import write_results
from common.rundir import TENSORBOARD_DIR, claimed, identity
from common.timing import Stopwatch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from torch_lsoc.discrete import (
    METHODS,
    Solution,
    check_lam,
    check_options,
)
from torch_lsoc.models import GridTeam
from torch_lsoc.studies import (
    ComponentsMismatch,
    DiscreteProblem,
    StudyHooks,
    component_path,
    discrete_study,
    load_components,
    save_components,
)

ENTRY = "discrete"
CONFIGS = Path(__file__).resolve().parent.parent / "configs"
COMPONENTS_DIR = "components"
# results.json's "timings"; the other phases' times are printed and logged to tensorboard.
TIMINGS = ("solve_components_s", "compose_s", "resolve_new_s")
HPARAMS = (
    "lam",
    "seed",
    "episodes",
    "max_steps",
    "dtype",
    "tasks.kappa",
    "tasks.new",
    "kernel.precision",
    "world.obstacles",
    "solver.method",
    "compose_from",
    "allow_unconverged",
)


class DType(Enum):
    float32 = "float32"
    float64 = "float64"


@dataclass
class TasksConfig:
    goals: dict[int, list[list[int]]] = MISSING  # {agent: [[row, col], ...]}: a subsystem's boundary
    components: list[dict[int, list[int]]] = MISSING  # [{agent: [row, col]}, ...] component targets
    new: dict[int, list[int]] = MISSING  # {agent: [row, col]} the new task's targets
    kappa: float = MISSING  # final cost h = kappa Σ_members |x_a - x_a^d|_1


@dataclass
class DiscreteConfig:
    """Schema of configs/discrete.yaml; world, graph, cost, kernel and solver are `_target_` nodes."""

    name: str = MISSING  # experiment name: run folders and tensorboard run names
    world: Any = MISSING
    graph: Any = MISSING
    cost: Any = MISSING  # {central agent: [cost terms]}
    tasks: TasksConfig = field(default_factory=TasksConfig)
    kernel: Any = MISSING
    solver: Any = MISSING
    starts: dict[int, list[int]] = MISSING  # {agent: [row, col]}
    lam: float = 1.0  # temperature λ
    seed: int = 0  # episode sampling
    episodes: int = 1000  # team episodes per policy
    max_steps: int = 50
    device: str = "cpu"
    dtype: DType = DType.float64
    compose_from: str | None = None  # a run folder: compose from its saved components, no solving
    # false: a solve or policy evaluation that did not converge stops the run (one line naming it);
    # true: keep going, and mark it converged: false in results.json, the components, the report
    # and tensorboard (composing from such components needs it too).
    allow_unconverged: bool = False
    heatmap_agent: int = 2  # V heat map over this agent's cells, the rest of its subsystem at their starts
    progress: bool = True  # tqdm bars on stderr
    # The number the task returns (an Optuna sweep minimises it): a dotted results.json key, `*`
    # summing over a level (common.results.objective); by default the composite's total optimality gap.
    objective: str = "subsystems.*.gap"


ConfigStore.instance().store(name="discrete_schema", node=DiscreteConfig)


def build(cfg: DictConfig) -> DiscreteProblem:
    """Instantiate and validate the configuration; raises :class:`ConfigError` naming the key."""
    device = usable_device(cfg.device)
    world = instantiate(cfg.world, "world")
    graph = instantiate(cfg.graph, "graph")
    try:  # a deleted or partly given group leaves '???' where a value should be
        tasks = OmegaConf.to_container(cfg.tasks, throw_on_missing=True)
    except MissingMandatoryValue as err:
        raise ConfigError(f"tasks.{err.full_key.removeprefix('tasks.')} has no value: give it, or keep the default tasks group") from None
    dtype = getattr(torch, cfg.dtype.value)
    check_memory(world, graph, tasks, dtype, device)
    with config_errors("tasks.goals, cost"):
        team = GridTeam(world, graph, tasks["goals"], instantiate(cfg.cost, "cost", target=False), dtype, device)
    with config_errors("starts"):
        starts = {a: world.check_cell(c, f"start of agent {a}") for a, c in cfg.starts.items()}
        if sorted(starts) != list(graph.agents):
            raise ValueError(f"give a start cell for each of the agents {list(graph.agents)}, got {sorted(starts)}")
        for agent, cell in starts.items():
            if cell in world.obstacles:
                raise ValueError(f"agent {agent} starts on the obstacle {list(cell)}")
    if not tasks["components"]:
        raise ConfigError("tasks.components: give at least one component task")
    with config_errors(None):
        components = [team.check_targets(c, f"tasks.components[{i}]") for i, c in enumerate(tasks["components"])]
        new = team.check_targets(tasks["new"], "tasks.new")
    if not 0 < cfg.tasks.kappa < float("inf"):
        raise ConfigError(f"tasks.kappa must be positive and finite, got {cfg.tasks.kappa}")
    warn_if_kappa_too_small(team, float(cfg.tasks.kappa))
    with config_errors("lam"):
        lam = check_lam(cfg.lam)
    check_seed(cfg.seed)
    for key in ("episodes", "max_steps"):
        if cfg[key] < 1:
            raise ConfigError(f"{key} must be >= 1, got {cfg[key]}")
    if cfg.heatmap_agent not in graph.agents:
        raise ConfigError(f"heatmap_agent must be one of the agents {list(graph.agents)}, got {cfg.heatmap_agent}")
    kernel = instantiate(cfg.kernel, "kernel")
    solver = instantiate(cfg.solver, "solver")
    if solver.keywords.get("method", "auto") not in METHODS:
        raise ConfigError(f"solver.method must be one of {list(METHODS)}, got {solver.keywords['method']!r}")
    for key in ("tol", "max_iter"):
        if key in solver.keywords:
            try:
                check_options(**{key: solver.keywords[key]})
            except ValueError as err:
                raise ConfigError(f"solver.{err}") from None
    if cfg.compose_from is not None and not (Path(cfg.compose_from) / COMPONENTS_DIR).is_dir():
        raise ConfigError(
            f"compose_from: {cfg.compose_from} has no {COMPONENTS_DIR}/ folder (a run of train/discrete.py saves one)"
        )
    return DiscreteProblem(team, starts, components, new, float(cfg.tasks.kappa), lam, kernel, solver)


def check_memory(world, graph, tasks: dict, dtype: torch.dtype, device: torch.device) -> None:
    """Refuse, before allocating anything, a world whose largest subsystem's solves cannot fit."""
    n_tasks = len(tasks.get("components") or []) or 1
    size = GridTeam.largest_solve(world, graph, tasks.get("goals") or {}, n_tasks, dtype)
    check_fits(
        "world",
        size.bytes,
        f"subsystem {size.central} (agents {', '.join(map(str, size.members))}) has {world.n_cells}^{len(size.members)} = "
        f"{size.joint:.3g} joint states; its solves ({n_tasks} components, a basis of {size.n_boundary}) in {dtype}",
        "use a smaller world, or a graph with smaller subsystems",
        device,
    )


def warn_if_kappa_too_small(team: GridTeam, kappa: float) -> None:
    """docs/discrete_experiment.md: κ must exceed a step's running cost (:meth:`GridTeam.kappa_below_step_cost`)."""
    low = team.kappa_below_step_cost(kappa)
    if low:
        steps = ", ".join(f"{j} (>= {q:.3g})" for j, q in low.items())
        warnings.warn(
            ConfigWarning(
                f"tasks.kappa = {kappa:g} does not exceed one step's running cost in subsystem(s) {steps}: stopping on a "
                "wrong goal cell then costs less than one more step, so the policies may end on goal cells other than "
                "their targets; raise tasks.kappa above it"
            ),
            stacklevel=2,
        )


class RunHooks(StudyHooks):
    """A solver's change per iteration to tensorboard as ``residual/<phase>/subsystem_<j>``; every
    solve's and evaluation's convergence to ``convergence`` (which stops the run at the first
    unconverged one unless allowed); the solved components saved into ``run_dir`` as soon as they exist."""

    def __init__(self, exp: DiscreteProblem, run_dir: Path, board: TensorboardRun, convergence: Convergence):
        self.exp, self.run_dir, self.board, self.convergence = exp, run_dir, board, convergence

    def components_solved(self, solved: dict[int, Solution], basis: dict[int, Solution]) -> None:
        save_components(self.exp, self.run_dir / COMPONENTS_DIR, solved, basis)

    def iteration(self, phase: str, central: int, iteration: int, change: float) -> None:
        self.board.series(f"residual/{phase.replace(' ', '_')}/subsystem_{central}")(iteration, change)

    def solved(self, phase: str, central: int, solution: Solution) -> None:
        self.convergence.solution(phase.replace(" ", "_"), central, solution)

    def evaluated(self, central: int, value) -> None:
        detail = f"GMRES relative residual {value.linear_residual:.3g} after {value.matvecs} operator applications"
        numbers = {"linear_residual": value.linear_residual, "residual": value.residual, "matvecs": value.matvecs}
        self.convergence.record("policy_evaluation", central, value.converged, detail, numbers, fix="")


def load_solved(exp: DiscreteProblem, run_dir: Path, convergence: Convergence) -> tuple[dict, dict]:
    """The component and basis ``log_z`` saved by the run in ``run_dir``, checked to be readable,
    of their kind, converged (or allowed not to be), and to solve the configured problem:
    ``({central: (F, *S)}, {central: (n_B, *S)})``."""
    try:
        saved = load_components(exp, Path(run_dir) / COMPONENTS_DIR)
    except ComponentsMismatch as err:
        raise ConfigError(f"compose_from: {err.path} solves another problem: its {SAVED_PARTS[err.part]} differs from this config's") from None
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(f"compose_from: {err}") from None
    components, basis = {}, {}
    for (j, is_basis), components_file in saved.items():
        path = component_path(Path(run_dir) / COMPONENTS_DIR, j, is_basis)
        detail = f"{components_file.metadata.get('solve', 'no solver details saved')}; loaded from {path}"
        fix = "re-solve them (a run without compose_from, with a larger solver.max_iter)"
        convergence.record("boundary_basis" if is_basis else "components", j, components_file.converged, detail, fix=fix)
        (basis if is_basis else components)[j] = components_file.log_z.to(exp.team.subsystems[j].q)
    return components, basis


# The parts SolvedComponents.mismatch names, in this config's words.
SAVED_PARTS = {
    "members": "subsystem members (graph)", "state_shape": "joint state shape (graph, world)", "passive": "passive dynamics (world)",
    "boundary": "boundary (tasks.goals)", "q": "running cost (cost, world.obstacles)", "lam": "lam",
    "final_costs": "component final costs (tasks.components, tasks.kappa)",
}


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """One run of the experiment into ``run_dir``; returns what it writes to ``results.json``.

    Everything that can be checked is checked before ``run_dir`` is claimed (common/rundir.py)
    and written to; ``results.json`` is written last.
    """
    exp = build(cfg)
    max_iter, tol = exp.solver.keywords.get("max_iter", "the default"), exp.solver.keywords.get("tol") or "the dtype default"
    convergence = Convergence(cfg.allow_unconverged, f"raise solver.max_iter (now {max_iter}) or loosen solver.tol (now {tol})")
    watch = Stopwatch()
    loaded = None
    if cfg.compose_from is not None:  # before anything is written: a mismatch is a configuration error
        with watch("load_components_s"):
            loaded = load_solved(exp, Path(cfg.compose_from), convergence)
    with claimed(Path(run_dir), identity(ENTRY, cfg)):
        return experiment(exp, cfg, Path(run_dir), loaded, convergence, dict(watch.seconds))


def experiment(exp: DiscreteProblem, cfg: DictConfig, run_dir: Path, loaded: tuple | None, convergence: Convergence,
               seconds: dict[str, float]) -> dict:
    """The run itself, in its claimed ``run_dir``; ``loaded``: the components of ``compose_from``."""
    board = TensorboardRun(run_dir / TENSORBOARD_DIR / run_name(cfg.name, cfg.seed))
    study = discrete_study(exp, episodes=cfg.episodes, max_steps=cfg.max_steps,
                           generator=torch.Generator(device=exp.team.device).manual_seed(cfg.seed), saved=loaded,
                           hooks=RunHooks(exp, run_dir, board, convergence), progress=cfg.progress)  # fmt: skip
    seconds = {**seconds, **study.timings}
    if loaded is not None:
        print(
            f"composed the new task {exp.new} from the components saved in {cfg.compose_from}, without solving: "
            f"{seconds['compose_s']:.4f} s (kernel weights), {seconds['compose_basis_s']:.4f} s (basis); "
            f"loading them took {seconds['load_components_s']:.2f} s"
        )
    results = {
        "subsystems": {str(j): {**r.as_dict(), **convergence.of(j)} for j, r in study.subsystems.items()},
        "episodes": {name: e.as_dict() for name, e in study.episodes.items()},
        "timings": {k: seconds.get(k) for k in TIMINGS},
        "converged": convergence.converged,
        "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
    }
    central = cfg.heatmap_agent
    heat = {f"component {f + 1}": lz for f, lz in enumerate(study.components[central])}
    heat.update({"kernel composite": study.composite[central], "optimum of the new task": study.optimum[central]})
    figures = write_figures(exp, cfg, run_dir, board, study.policies, study.samples, results["episodes"], heat)
    log_results(board, results, seconds)
    board.close()
    # Last: a run killed before this line leaves no results.json, so it does not look finished.
    results_path = write_results(run_dir, results)
    report(results, seconds, results_path, figures, board.log_dir, run_dir if loaded is None else None, convergence.unconverged())
    return results


def write_figures(exp, cfg, run_dir: Path, board: TensorboardRun, policies, samples, episode_results, heat) -> list[Path]:
    """One trajectory figure per policy and the ``V`` heat map: PNGs in ``run_dir/figures``, and
    images in tensorboard."""
    grid = exp.team.grid
    figures = []
    for name, trajectory in samples.items():
        paths = {a: [grid.cell(int(i)) for i in trajectory[:, a - 1]] for a in exp.starts}
        title = f"{name.replace('_', ' ')}: one sampled episode (success {episode_results[name]['success_rate']:.1%} of {cfg.episodes})"
        figure = grid_trajectories(grid.rows, grid.cols, grid.obstacles, paths, policies[name].targets, title)
        figures.append(save_figure(figure, run_dir / "figures" / f"{name}.png"))
        board.figure(f"trajectories/{name}", figure)
    central = cfg.heatmap_agent
    members = exp.team.subsystems[central].members
    index = tuple(slice(None) if a == central else grid.index(exp.starts[a]) for a in members)
    values = {name: (-exp.lam * lz[index]).reshape(grid.rows, grid.cols).cpu().numpy() for name, lz in heat.items()}
    others = ", ".join(f"UAV {a} at {list(exp.starts[a])}" for a in members if a != central)
    figure = grid_values(
        grid.rows, grid.cols, grid.obstacles, values, f"V of subsystem {central} over UAV {central}'s cells ({others})"
    )
    figures.append(save_figure(figure, run_dir / "figures" / "value_heatmap.png"))
    board.figure("value/heatmap", figure)
    return figures


def log_results(board: TensorboardRun, results: dict, seconds: dict[str, float]) -> None:
    """The results as namespaced scalars, and the hyper-parameters for the HParams view."""
    scalars = {}
    for j, sub in results["subsystems"].items():
        scalars.update({f"weights/subsystem_{j}/component_{f + 1}": w for f, w in enumerate(sub["weights"])})
        scalars[f"gap/subsystem_{j}"] = sub["gap"]
        scalars[f"exactness/subsystem_{j}"] = sub["composite_vs_direct_max_abs"]
        scalars[f"value/subsystem_{j}/new_optimal"] = sub["V_start_new_optimal"]
        scalars[f"value/subsystem_{j}/composite_on_new"] = sub["V_start_composite_on_new"]
        scalars.update({f"converged/subsystem_{j}/{phase}": float(p["converged"]) for phase, p in sub["phases"].items()})
    for name, summary in results["episodes"].items():
        scalars.update({f"perf/{name}/{k}": summary[k] for k in ("success_rate", "mean_steps", "mean_cost")})
    scalars.update({f"time/{k}": v for k, v in seconds.items()})
    board.scalars(scalars)
    metrics = {k: v for k, v in scalars.items() if k.startswith(("gap/", "weights/", "converged/")) or k.endswith("/success_rate")}
    board.hparams(select(results["config"], HPARAMS), metrics)


def report(
    results: dict, seconds: dict[str, float], results_path: Path, figures: list[Path], log_dir: Path, solved_in: Path | None,
    unconverged: list[str] = (),
) -> None:
    for line in unconverged:
        print(f"NOT CONVERGED (allow_unconverged=true; results.json says converged: false): {line}")
    for j, sub in results["subsystems"].items():
        weights = ", ".join(f"{w:.3f}" for w in sub["weights"])
        print(
            f"subsystem {j} {sub['agents']}: weights ({weights}), gap {sub['gap']:.4g} (composite on the new task "
            f"{sub['V_start_composite_on_new']:.4g}, optimum {sub['V_start_new_optimal']:.4g}), "
            f"exactness {sub['composite_vs_direct_max_abs']:.1e}" + ("" if sub["converged"] else " [NOT CONVERGED]")
        )
    for name, s in results["episodes"].items():
        print(
            f"{name:>17}: success {s['success_rate']:.3f}, mean steps {s['mean_steps']:.2f}, mean cost {s['mean_cost']:.1f}, "
            f"most frequent end {next(iter(s['terminal_cells']))}"
        )
    print("timings: " + ", ".join(f"{k} {v:.3f}" for k, v in seconds.items()))
    print_outputs(results_path, figures, log_dir)
    if solved_in is not None:
        print(
            f"components:  {solved_in / COMPONENTS_DIR} (compose later: python train/discrete.py compose_from={solved_in} tasks.new=...)"
        )


def hydra_task(cfg: DictConfig) -> float | None:
    """One run into Hydra's output folder; returns ``cfg.objective`` of its results (what a sweeper optimises)."""
    return task_objective(run(cfg, Path(HydraConfig.get().runtime.output_dir)), cfg.objective)


def main() -> None:
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="discrete")


if __name__ == "__main__":
    main()
