"""The paper's discrete multi-UAV experiment end to end (DESIGN §3; configs/discrete.yaml).

    python train/discrete.py                                  # experiment=uav_grid
    python train/discrete.py kernel.precision=[1,4] episodes=200
    python train/discrete.py -m kernel.precision=[1,1],[1,4]  # a sweep; train/summarize.py reads it
    python train/discrete.py compose_from=RUN_DIR tasks.new={1:[3,3],2:[2,3],3:[5,5]}

One run: solves the component tasks of every subsystem (one batched solve each) and the boundary
basis; composes the new task with kernel weights (Theorem 1) and with the basis (exact); re-solves
the new task; checks composition exactness; measures the kernel composite's optimality gap by
exact policy evaluation; simulates team episodes of every policy; writes ``results.json``,
figures, the solved components and a tensorboard run into the run directory. ``compose_from``
reuses a run's saved components and basis instead of solving anything.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Dict, List, Optional

import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf
from torch import Tensor
from tqdm import tqdm

from common.config import ConfigError, config_errors, instantiate, run_hydra
from common.logging import TensorboardRun, run_name, select
from common.plots import grid_trajectories, grid_values, save_figure
from common.results import write_results
from torch_lsoc import compose_final_cost, compose_log_z
from torch_lsoc.discrete import (
    GridTeam,
    Solution,
    SolvedComponents,
    SubsystemPolicy,
    TeamEpisodes,
    compose_basis,
    evaluate_policy,
    simulate_team,
    solve_basis,
)
from torch_lsoc.discrete.problem import FirstExitProblem, check_lam
from torch_lsoc.discrete.solve import METHODS
from torch_lsoc.discrete.team import Subsystem, TargetKernel

Cell = tuple[int, int]


class DType(Enum):
    float32 = "float32"
    float64 = "float64"


@dataclass
class TasksConfig:
    goals: Dict[int, List[List[int]]] = MISSING  # {agent: [[row, col], ...]} goal cells
    components: List[Dict[int, List[int]]] = MISSING  # [{agent: [row, col]}, ...] component targets
    new: Dict[int, List[int]] = MISSING  # {agent: [row, col]} the new task's targets
    kappa: float = MISSING  # final cost h = kappa Σ_members |x_a - x_a^d|_1


@dataclass
class DiscreteConfig:
    """Schema of configs/discrete.yaml; world, graph, cost, kernel, solver are `_target_` nodes."""

    name: str = MISSING  # experiment name: run folders and tensorboard run names
    world: Any = MISSING
    graph: Any = MISSING
    cost: Any = MISSING  # {central agent: [cost terms]}
    tasks: TasksConfig = field(default_factory=TasksConfig)
    kernel: Any = MISSING
    solver: Any = MISSING
    starts: Dict[int, List[int]] = MISSING  # {agent: [row, col]}
    lam: float = 1.0  # temperature λ
    seed: int = 0  # episode sampling
    episodes: int = 1000  # team episodes per policy
    max_steps: int = 50
    device: str = "cpu"
    dtype: DType = DType.float64
    compose_from: Optional[str] = None  # a run folder: compose from its saved components, no solving
    heatmap_agent: int = 2  # V heat map over this agent's cells, its subsystem's others at their starts
    progress: bool = True  # tqdm bars on stderr


ConfigStore.instance().store(name="discrete_schema", node=DiscreteConfig)

COMPONENTS_DIR = "components"
CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@dataclass(frozen=True)
class Experiment:
    """A validated configuration: everything a run needs, built before any solving."""

    team: GridTeam
    starts: dict[int, Cell]
    components: list[dict[int, Cell]]
    new: dict[int, Cell]
    kappa: float
    lam: float
    kernel: TargetKernel
    solver: Callable[..., Solution]

    def start_state(self, central: int) -> tuple[int, ...]:
        """The subsystem's joint start state (member state indices)."""
        return tuple(self.team.grid.index(self.starts[a]) for a in self.team.subsystems[central].members)

    def state_indices(self, cells: dict[int, Cell]) -> Tensor:
        """``(N,)`` state index of every agent's cell."""
        return torch.tensor([self.team.grid.index(cells[a]) for a in sorted(cells)], device=self.team.device)


def build(cfg: DictConfig) -> Experiment:
    """Instantiate and validate the configuration; raises :class:`ConfigError` naming the key."""
    dtype = getattr(torch, cfg.dtype.value)
    try:
        device = torch.empty(0, device=cfg.device).device
    except Exception as err:  # torch raises RuntimeError or AssertionError, depending on the device
        raise ConfigError(f"device: {cfg.device!r} is not usable here ({str(err).splitlines()[0]})") from None
    world = instantiate(cfg.world, "world")
    graph = instantiate(cfg.graph, "graph")
    costs = instantiate(cfg.cost, "cost")
    tasks = OmegaConf.to_container(cfg.tasks)
    with config_errors("team"):
        team = GridTeam(world, graph, tasks["goals"], costs, dtype, device)
    with config_errors("starts"):
        starts = {int(a): world.check_cell(c, f"start of agent {a}") for a, c in cfg.starts.items()}
        if sorted(starts) != list(graph.agents):
            raise ValueError(f"must give a start cell for agents {list(graph.agents)}, got {sorted(starts)}")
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
    with config_errors("lam"):
        lam = check_lam(cfg.lam)
    for key in ("episodes", "max_steps"):
        if cfg[key] < 1:
            raise ConfigError(f"{key} must be >= 1, got {cfg[key]}")
    if cfg.heatmap_agent not in graph.agents:
        raise ConfigError(f"heatmap_agent must be one of the agents {list(graph.agents)}, got {cfg.heatmap_agent}")
    kernel = instantiate(cfg.kernel, "kernel")
    solver = instantiate(cfg.solver, "solver")
    if solver.keywords.get("method", "auto") not in METHODS:
        raise ConfigError(f"solver.method must be one of {list(METHODS)}, got {solver.keywords['method']!r}")
    if cfg.compose_from is not None and not (Path(cfg.compose_from) / COMPONENTS_DIR).is_dir():
        raise ConfigError(f"compose_from: {cfg.compose_from} has no {COMPONENTS_DIR}/ folder (a run of train/discrete.py saves one)")
    return Experiment(team, starts, components, new, float(cfg.tasks.kappa), lam, kernel, solver)


def component_path(run_dir: Path, central: int, basis: bool) -> Path:
    return Path(run_dir) / COMPONENTS_DIR / f"{'basis' if basis else 'tasks'}_subsystem_{central}.pt"


def problem_mismatch(saved: FirstExitProblem, sub: Subsystem, lam: float) -> str | None:
    """What of the saved problem differs from the configured subsystem (None: the same problem)."""
    if saved.state_shape != tuple(sub.q.shape):
        return f"joint state shape {saved.state_shape} vs {tuple(sub.q.shape)}"
    factors_same = all(
        torch.equal(a.successors.cpu(), b.successors.cpu()) and torch.allclose(a.log_p.cpu().to(b.log_p.dtype), b.log_p.cpu())
        for a, b in zip(saved.passive.factors, sub.passive.factors)
    )
    checks = (
        ("passive dynamics (world)", factors_same),
        ("boundary (tasks.goals)", torch.equal(saved.boundary.cpu(), sub.boundary.cpu())),
        ("running cost (cost, world.obstacles)", torch.allclose(saved.q.cpu().to(sub.q.dtype), sub.q.cpu(), rtol=1e-6)),
        ("lam", saved.lam == lam),
    )
    return next((what for what, same in checks if not same), None)


def load_solved(exp: Experiment, run_dir: Path, h_components: dict[int, Tensor]) -> tuple[dict, dict]:
    """The component and basis ``log_z`` saved by the run in ``run_dir``, checked to belong to the
    configured problem: ``({central: (F, *S)}, {central: (n_B, *S)})``."""
    components, basis = {}, {}
    for central, sub in exp.team.subsystems.items():
        for is_basis, out in ((False, components), (True, basis)):
            path = component_path(run_dir, central, is_basis)
            if not path.exists():
                raise ConfigError(f"compose_from: {path} not found")
            saved = SolvedComponents.load(path)
            what = problem_mismatch(saved.problem, sub, exp.lam)
            if what is None and not is_basis:
                expected = torch.where(sub.boundary, -h_components[central] / exp.lam, -torch.inf).cpu()
                same = saved.problem.log_z_boundary.shape == expected.shape and torch.allclose(
                    saved.problem.log_z_boundary.to(expected.dtype), expected, rtol=1e-6
                )
                what = None if same else "component final costs (tasks.components, tasks.kappa)"
            if what is not None:
                raise ConfigError(f"compose_from: {path} was solved for another problem: its {what} differs from this config's")
            out[central] = saved.log_z.to(device=sub.q.device, dtype=sub.q.dtype)
    return components, basis


def episode_summary(episodes: TeamEpisodes, exp: Experiment, max_steps: int) -> dict:
    """Success rate, mean steps (until every agent froze, else ``max_steps``), mean team cost and
    the count of each terminal joint cell ``"[[r,c],...]"``, most frequent first."""
    frozen = (episodes.freeze_steps >= 0).all(1)
    steps = torch.where(frozen, episodes.freeze_steps.max(1).values, max_steps)
    finals, counts = torch.unique(episodes.trajectories[:, -1], dim=0, return_counts=True)
    order = counts.argsort(descending=True, stable=True)
    cells = {
        json.dumps([list(exp.team.grid.cell(int(i))) for i in finals[k]], separators=(",", ":")): int(counts[k])
        for k in order.tolist()
    }
    return {
        "success_rate": episodes.success.double().mean().item(),
        "mean_steps": steps.double().mean().item(),
        "mean_cost": episodes.total_costs.double().mean().item(),
        "terminal_cells": cells,
    }


def max_abs_finite(a: Tensor, b: Tensor) -> float:
    """``max |a - b|`` over states where both are finite; ``inf`` if they are finite on different states."""
    finite_a, finite_b = torch.isfinite(a), torch.isfinite(b)
    if not torch.equal(finite_a, finite_b):
        return float("inf")
    return (a - b).abs()[finite_a].max().item() if bool(finite_a.any()) else 0.0


class Phases:
    """Runs one computation per subsystem with a progress bar, timing it and logging the solver's
    change per iteration to tensorboard (``residual/<phase>/subsystem_<j>``)."""

    def __init__(self, exp: Experiment, board: TensorboardRun, progress: bool):
        self.exp, self.board, self.progress = exp, board, progress

    def each(self, phase: str, compute: Callable[[Subsystem, Callable[[int, float], None]], Solution]) -> tuple[dict, float]:
        """``({central: compute(subsystem, callback)}, seconds)``."""
        out, seconds = {}, 0.0
        bar = tqdm(self.exp.team.subsystems.items(), desc=phase, disable=not self.progress, file=sys.stderr)
        for j, sub in bar:
            series = self.board.series(f"residual/{phase.replace(' ', '_')}/subsystem_{j}")

            def callback(iteration: int, change: float) -> None:
                series(iteration, change)
                bar.set_postfix(subsystem=j, iteration=iteration, change=f"{change:.1e}", refresh=False)

            start = time.perf_counter()
            out[j] = compute(sub, callback)
            seconds += time.perf_counter() - start
        return out, seconds

    def solve(self, phase: str, h: dict[int, Tensor]) -> tuple[dict[int, Solution], float]:
        """The configured solver on final costs ``h[central] (F, *S)`` of every subsystem."""
        exp = self.exp
        return self.each(phase, lambda sub, cb: exp.solver(sub.passive, sub.q, sub.boundary, h[sub.central], exp.lam, callback=cb))

    def solve_basis(self) -> tuple[dict[int, Solution], float]:
        exp = self.exp
        return self.each(
            "boundary basis",
            lambda sub, cb: solve_basis(sub.passive, sub.q, sub.boundary, exp.lam, **exp.solver.keywords, callback=cb),
        )


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """One run of the experiment into ``run_dir``; returns what it writes to ``results.json``."""
    exp = build(cfg)
    team, lam, run_dir, solving = exp.team, exp.lam, Path(run_dir), cfg.compose_from is None
    subsystems = team.subsystems
    h_comp = {j: torch.stack([team.final_cost(j, c, exp.kappa) for c in exp.components]) for j in subsystems}
    h_new = {j: team.final_cost(j, exp.new, exp.kappa) for j in subsystems}
    timings: dict[str, float | None] = {"solve_components_s": None, "compose_s": None, "resolve_new_s": None}
    other_timings: dict[str, float] = {}
    if not solving:
        start = time.perf_counter()
        components, basis = load_solved(exp, Path(cfg.compose_from), h_comp)
        other_timings["load_components_s"] = time.perf_counter() - start
    board = TensorboardRun(run_dir / "tensorboard" / run_name(cfg.name, cfg.seed))
    phases = Phases(exp, board, cfg.progress)
    if solving:
        solved, timings["solve_components_s"] = phases.solve("components", h_comp)
        solved_basis, other_timings["solve_basis_s"] = phases.solve_basis()
        components = {j: s.log_z for j, s in solved.items()}
        basis = {j: s.log_z for j, s in solved_basis.items()}
        save_solved(exp, run_dir, solved, solved_basis)

    start = time.perf_counter()
    log_w = {j: exp.kernel.log_weights(team, j, exp.components, exp.new) for j in subsystems}
    kernel_lz = {j: compose_log_z(components[j], log_w[j]) for j in subsystems}
    timings["compose_s"] = time.perf_counter() - start
    start = time.perf_counter()
    basis_lz = {j: compose_basis(basis[j], h_new[j], s.boundary, lam) for j, s in subsystems.items()}
    other_timings["compose_basis_s"] = time.perf_counter() - start
    h_composed = {j: compose_final_cost(h_comp[j], log_w[j], lam) for j in subsystems}
    if solving:
        resolved, timings["resolve_new_s"] = phases.solve("resolve new", h_new)
        optimum = {j: s.log_z[0] for j, s in resolved.items()}
        direct = {j: s.log_z[0] for j, s in phases.solve("direct composed", h_composed)[0].items()}
    else:
        print(
            f"composed the new task {exp.new} from the components saved in {cfg.compose_from}, without solving: "
            f"{timings['compose_s']:.4f} s (kernel weights), {other_timings['compose_basis_s']:.4f} s (basis); "
            f"loading them took {other_timings['load_components_s']:.2f} s"
        )
        # The boundary basis composes any final cost exactly: it stands in for the direct solves.
        optimum = basis_lz
        direct = {j: compose_basis(basis[j], h_composed[j], s.boundary, lam) for j, s in subsystems.items()}
    on_new, other_timings["evaluate_s"] = phases.each(
        "policy evaluation", lambda sub, cb: evaluate_policy(kernel_lz[sub.central], sub.passive, sub.q, sub.boundary, h_new[sub.central], lam).value[0]
    )

    subsystem_results = {}
    for j, sub in subsystems.items():
        s0 = exp.start_state(j)
        v_opt, v_comp = -lam * optimum[j][s0].item(), on_new[j][s0].item()
        subsystem_results[str(j)] = {
            "agents": list(sub.members),
            "n_joint": sub.q.numel(),
            "n_boundary": int(sub.boundary.sum()),
            "weights": log_w[j].exp().tolist(),
            "logz_start_components": components[j][(slice(None), *s0)].tolist(),
            "logz_start_composite": kernel_lz[j][s0].item(),
            "composite_vs_direct_max_abs": max_abs_finite(kernel_lz[j], direct[j]),
            "V_start_new_optimal": v_opt,
            "V_start_composite_on_new": v_comp,
            "gap": v_comp - v_opt,
        }

    policies = {
        f"component_{f + 1}": ({j: components[j][f] for j in subsystems}, {j: h_comp[j][f] for j in subsystems}, targets)
        for f, targets in enumerate(exp.components)
    }
    policies["kernel_composite"] = (kernel_lz, h_new, exp.new)
    policies["basis_composite"] = (basis_lz, h_new, exp.new)
    if solving:
        policies["resolved_new"] = (optimum, h_new, exp.new)
    start = time.perf_counter()
    episode_results, samples = simulate(exp, cfg, policies)
    other_timings["simulate_s"] = time.perf_counter() - start

    results = {
        "subsystems": subsystem_results,
        "episodes": episode_results,
        "timings": timings,
        "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
    }
    results_path = write_results(run_dir, results)
    heat_panels = {f"component {f + 1}": components_f for f, components_f in enumerate(components[cfg.heatmap_agent])}
    heat_panels.update({"kernel composite": kernel_lz[cfg.heatmap_agent], "optimum of the new task": optimum[cfg.heatmap_agent]})
    figures = write_figures(exp, cfg, run_dir, board, policies, samples, episode_results, heat_panels)
    log_results(board, cfg, results, other_timings)
    board.close()
    report(results_path, figures, board.log_dir, run_dir if solving else None, results, other_timings)
    return results


def save_solved(exp: Experiment, run_dir: Path, solved: dict[int, Solution], basis: dict[int, Solution]) -> None:
    for j, sub in exp.team.subsystems.items():
        meta = {"members": list(sub.members), "kappa": exp.kappa, "targets": [{a: list(c[a]) for a in c} for c in exp.components]}
        SolvedComponents(solved[j].problem, solved[j].log_z, {**meta, "kind": "tasks"}).save(component_path(run_dir, j, False))
        SolvedComponents(basis[j].problem, basis[j].log_z, {**meta, "kind": "boundary basis"}).save(component_path(run_dir, j, True))


def simulate(exp: Experiment, cfg: DictConfig, policies: dict) -> tuple[dict, dict]:
    """Team episodes of every policy ``{name: ({central: log_z}, {central: final cost}, targets)}``:
    ``({name: summary}, {name: (T+1, N) first sampled trajectory})``."""
    generator = torch.Generator(device=exp.team.device).manual_seed(cfg.seed)
    starts = exp.state_indices(exp.starts)
    summaries, samples = {}, {}
    for name, (log_z, final_cost, targets) in tqdm(policies.items(), desc="episodes", disable=not cfg.progress, file=sys.stderr):
        team_policy = {
            j: SubsystemPolicy(j, s.members, s.passive, s.q, s.boundary, log_z[j], final_cost[j])
            for j, s in exp.team.subsystems.items()
        }
        episodes = simulate_team(
            team_policy, starts, exp.state_indices(targets), cfg.episodes, max_steps=cfg.max_steps, lam=exp.lam, generator=generator
        )
        summaries[name] = episode_summary(episodes, exp, cfg.max_steps)
        samples[name] = episodes.trajectories[0].cpu()
    return summaries, samples


def write_figures(exp, cfg, run_dir: Path, board: TensorboardRun, policies, samples, episode_results, heat_panels) -> list[Path]:
    """One trajectory figure per policy and the ``V`` heat map, as PNGs in ``run_dir/figures`` and
    in tensorboard."""
    grid = exp.team.grid
    figures = []
    for name, trajectory in samples.items():
        paths = {a: [grid.cell(int(i)) for i in trajectory[:, a - 1]] for a in exp.starts}
        rate = episode_results[name]["success_rate"]
        title = f"{name.replace('_', ' ')}: one sampled episode (success {rate:.1%} of {cfg.episodes})"
        figure = grid_trajectories(grid.rows, grid.cols, grid.obstacles, paths, policies[name][2], title)
        figures.append(save_figure(figure, run_dir / "figures" / f"{name}.png"))
        board.figure(f"trajectories/{name}", figure)
    central = cfg.heatmap_agent
    members = exp.team.subsystems[central].members
    index = tuple(slice(None) if a == central else grid.index(exp.starts[a]) for a in members)
    values = {name: (-exp.lam * log_z[index]).reshape(grid.rows, grid.cols).cpu().numpy() for name, log_z in heat_panels.items()}
    others = ", ".join(f"UAV {a} at {list(exp.starts[a])}" for a in members if a != central)
    figure = grid_values(grid.rows, grid.cols, grid.obstacles, values, f"V of subsystem {central} over UAV {central}'s cells ({others})")
    figures.append(save_figure(figure, run_dir / "figures" / "value_heatmap.png"))
    board.figure("value/heatmap", figure)
    return figures


HPARAMS = ("lam", "seed", "episodes", "max_steps", "dtype", "tasks.kappa", "tasks.new", "kernel.precision", "world.obstacles", "solver.method", "compose_from")


def log_results(board: TensorboardRun, cfg: DictConfig, results: dict, other_timings: dict) -> None:
    """The results as namespaced scalars, and the hyper-parameters for the HParams view."""
    scalars = {}
    for j, sub in results["subsystems"].items():
        scalars.update({f"weights/subsystem_{j}/component_{f + 1}": w for f, w in enumerate(sub["weights"])})
        scalars[f"gap/subsystem_{j}"] = sub["gap"]
        scalars[f"exactness/subsystem_{j}"] = sub["composite_vs_direct_max_abs"]
        scalars[f"value/subsystem_{j}/new_optimal"] = sub["V_start_new_optimal"]
        scalars[f"value/subsystem_{j}/composite_on_new"] = sub["V_start_composite_on_new"]
    for name, summary in results["episodes"].items():
        scalars.update({f"perf/{name}/{k}": summary[k] for k in ("success_rate", "mean_steps", "mean_cost")})
    timings = {**results["timings"], **other_timings}
    scalars.update({f"time/{k}": v for k, v in timings.items() if v is not None})
    board.scalars(scalars)
    metrics = {k: v for k, v in scalars.items() if k.startswith(("gap/", "weights/")) or k.endswith("/success_rate")}
    board.hparams(select(results["config"], HPARAMS), metrics)


def report(results_path: Path, figures: list[Path], log_dir: Path, components_run: Path | None, results: dict, other_timings: dict) -> None:
    for j, sub in results["subsystems"].items():
        weights = ", ".join(f"{w:.3f}" for w in sub["weights"])
        print(
            f"subsystem {j} {sub['agents']}: weights ({weights}), gap {sub['gap']:.4g} "
            f"(composite on new {sub['V_start_composite_on_new']:.4g} vs optimal {sub['V_start_new_optimal']:.4g}), "
            f"exactness {sub['composite_vs_direct_max_abs']:.1e}"
        )
    for name, summary in results["episodes"].items():
        top = next(iter(summary["terminal_cells"]))
        print(f"{name:>17}: success {summary['success_rate']:.3f}, mean steps {summary['mean_steps']:.2f}, "
              f"mean cost {summary['mean_cost']:.1f}, most frequent end {top}")
    timings = {**results["timings"], **other_timings}
    print("timings: " + ", ".join(f"{k} {v:.3f}" for k, v in timings.items() if v is not None))
    print(f"results:     {results_path}")
    print(f"figures:     {results_path.parent / 'figures'} ({len(figures)} PNGs)")
    print(f"tensorboard: tensorboard --logdir {log_dir.parent}")
    if components_run is not None:
        print(f"components:  {components_run / COMPONENTS_DIR} (compose later: python train/discrete.py compose_from={components_run} tasks.new=...)")


def hydra_task(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


def main() -> None:
    run_hydra(hydra_task, config_path=str(CONFIGS), config_name="discrete")


if __name__ == "__main__":
    main()
