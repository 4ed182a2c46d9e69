"""The paper's discrete experiment as a Hydra-free study (docs/discrete_experiment.md).

Solve every subsystem's component tasks (or take saved ones), compose the new task from them with
the kernel weights (Theorem 1) and exactly from the boundary basis, re-solve the new task and the
composed final cost directly, evaluate the composite policy exactly on the new task, and run team
episodes of every policy. One :class:`DiscreteResult` out.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from .._compose import compose_final_cost, compose_log_z
from ..discrete import (
    PolicyValue,
    Solution,
    SubsystemPolicy,
    TeamTrajectory,
    compose_basis,
    evaluate_policy,
    run_team,
    solve_basis,
)
from ..models import GridTeam, GridWorld, TargetKernel

Cell = tuple[int, int]


@dataclass(frozen=True)
class DiscreteProblem:
    """A validated problem: the team, every agent's start, the component tasks and the new one
    (``{agent: cell}`` each), the final cost's ``κ``, ``λ``, the kernel and the solver (``solve``,
    or a ``functools.partial`` of it with options, which the boundary basis solve then shares)."""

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

    def component_final_costs(self) -> dict[int, Tensor]:
        """``{j: h (F, *S)}`` of the component tasks."""
        return {j: torch.stack([self.team.final_cost(j, c, self.kappa) for c in self.components]) for j in self.team.subsystems}

    def new_final_costs(self) -> dict[int, Tensor]:
        """``{j: h (*S)}`` of the new task."""
        return {j: self.team.final_cost(j, self.new, self.kappa) for j in self.team.subsystems}


class StudyHooks:
    """What a caller watches of a study: every solver iteration, every solve, every policy
    evaluation (each may raise to stop the run). The default does nothing."""

    def iteration(self, phase: str, central: int, iteration: int, change: float) -> None:
        """A solver's change in ``log Z`` after ``iteration`` (phases: ``components``, ``boundary basis``, ``resolve new``, ``direct composed``)."""

    def solved(self, phase: str, central: int, solution: Solution) -> None:
        """A finished solve."""

    def evaluated(self, central: int, value: PolicyValue) -> None:
        """A finished exact policy evaluation."""

    def components_solved(self, solved: dict[int, Solution], basis: dict[int, Solution]) -> None:
        """Every subsystem's component and boundary-basis solves, as soon as they exist (before
        anything later can stop the run): the moment to save them."""


@dataclass(frozen=True)
class TeamPolicy:
    """A team policy: per subsystem the ``log_z (*S)`` acted on and the final cost ``(*S)`` charged; its targets."""

    log_z: dict[int, Tensor]
    final_cost: dict[int, Tensor]
    targets: dict[int, Cell]


@dataclass(frozen=True)
class EpisodeSummary:
    """Team episodes of one policy: success rate, mean steps (until every agent froze, else the
    step limit), mean team cost and the count of each terminal joint cell ``"[[r,c],...]"``, most frequent first."""

    success_rate: float
    mean_steps: float
    mean_cost: float
    terminal_cells: dict[str, int]

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def episode_summary(episodes: TeamTrajectory, grid: GridWorld, max_steps: int) -> EpisodeSummary:
    """The :class:`EpisodeSummary` of ``episodes`` run with at most ``max_steps`` steps."""
    frozen = (episodes.freeze_steps >= 0).all(1)
    steps = torch.where(frozen, episodes.freeze_steps.max(1).values, max_steps)
    finals, counts = torch.unique(episodes.states[-1], dim=0, return_counts=True)
    cells = {}
    for k in counts.argsort(descending=True, stable=True).tolist():
        cells[json.dumps([grid.cell(int(i)) for i in finals[k]], separators=(",", ":"))] = int(counts[k])
    return EpisodeSummary(episodes.success.double().mean().item(), steps.double().mean().item(),
                          episodes.total_costs.double().mean().item(), cells)  # fmt: skip


def simulate_policies(
    problem: DiscreteProblem, policies: dict[str, TeamPolicy], episodes: int, max_steps: int, generator: torch.Generator,
    progress: bool = True,
) -> tuple[dict[str, EpisodeSummary], dict[str, Tensor]]:  # fmt: skip
    """Team episodes of every policy from the problem's starts, one ``generator`` drawn in turn:
    ``({name: summary}, {name: (T+1, N) the first episode's cells})``."""
    starts = problem.state_indices(problem.starts)
    summaries, samples = {}, {}
    for name, policy in tqdm(policies.items(), desc="episodes", disable=not progress, file=sys.stderr):
        team_policy = {j: SubsystemPolicy(j, s.members, s.passive, s.q, s.boundary, policy.log_z[j], policy.final_cost[j])
                       for j, s in problem.team.subsystems.items()}  # fmt: skip
        run = run_team(team_policy, starts, problem.state_indices(policy.targets), episodes=episodes,
                       max_steps=max_steps, lam=problem.lam, generator=generator)  # fmt: skip
        summaries[name] = episode_summary(run, problem.team.grid, max_steps)
        samples[name] = run.states[:, 0].cpu()
    return summaries, samples


def max_abs_finite(a: Tensor, b: Tensor) -> float:
    """``max |a - b|`` over states where both are finite; ``inf`` if they are finite on different states."""
    finite = torch.isfinite(a)
    if not torch.equal(finite, torch.isfinite(b)):
        return float("inf")
    return (a - b)[finite].abs().max().item() if bool(finite.any()) else 0.0


@dataclass(frozen=True)
class SubsystemResult:
    """One subsystem's composition at the start state ``s0``: members, sizes, kernel weights, ``log Z``
    of the components and of the composite, how far the composite is from the direct solve of the
    composed final cost (``composite_vs_direct_max_abs``, 0 up to the solves' tolerance by Theorem 1),
    the new task's optimal value and the composite policy's exact value on it, and their ``gap``."""

    agents: list[int]
    n_joint: int
    n_boundary: int
    weights: list[float]
    logz_start_components: list[float]
    logz_start_composite: float
    composite_vs_direct_max_abs: float
    V_start_new_optimal: float
    V_start_composite_on_new: float
    gap: float
    basis_vs_resolved_max_abs: float | None  # None when composing from saved components

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class DiscreteResult:
    """Every subsystem's composition, every policy's episodes, and what the figures need."""

    subsystems: dict[int, SubsystemResult]
    episodes: dict[str, EpisodeSummary]
    policies: dict[str, TeamPolicy]
    samples: dict[str, Tensor]
    components: dict[int, Tensor]  # {j: log_z (F, *S)}
    composite: dict[int, Tensor]  # {j: the kernel composite's log_z (*S)}
    optimum: dict[int, Tensor]  # {j: the new task's log_z (*S)}
    solved: dict[int, Solution] | None  # the component solves (None when composed from saved ones)
    solved_basis: dict[int, Solution] | None
    timings: dict[str, float]


@contextmanager
def _timed(timings: dict[str, float], key: str) -> Iterator[None]:
    start = time.perf_counter()
    yield
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - start


def discrete_study(
    problem: DiscreteProblem, *, episodes: int, max_steps: int, generator: torch.Generator,
    saved: tuple[dict[int, Tensor], dict[int, Tensor]] | None = None, hooks: StudyHooks | None = None,
    progress: bool = True,
) -> DiscreteResult:  # fmt: skip
    """Run the study. ``saved``: the components' and boundary basis' ``log_z`` of an earlier run
    (``({j: (F, *S)}, {j: (n_B, *S)})``): composed without solving, the basis composite standing in
    for the re-solved new task. ``generator``: the team episodes' draws."""
    hooks = hooks or StudyHooks()
    team, lam, solving = problem.team, problem.lam, saved is None
    subsystems, timings = team.subsystems, {}
    h_comp, h_new = problem.component_final_costs(), problem.new_final_costs()

    def each(phase: str, compute: Callable) -> dict[int, Any]:
        out = {}
        with tqdm(subsystems.items(), desc=phase, disable=not progress, file=sys.stderr) as bar:
            for j, sub in bar:
                def callback(iteration: int, change: float, j=j) -> None:
                    hooks.iteration(phase, j, iteration, change)
                    bar.set_postfix(subsystem=j, iteration=iteration, change=f"{change:.1e}", refresh=False)

                out[j] = compute(sub, callback)
        return out

    def solve_all(phase: str, solve: Callable) -> dict[int, Solution]:
        def compute(sub, callback) -> Solution:
            solution = solve(sub, callback)
            hooks.solved(phase, sub.central, solution)
            return solution

        return each(phase, compute)

    def solve_each(phase: str, h: dict[int, Tensor]) -> dict[int, Solution]:
        return solve_all(phase, lambda sub, cb: problem.solver(sub.passive, sub.q, sub.boundary, h[sub.central], lam, callback=cb))

    solved = solved_basis = None
    if solving:
        with _timed(timings, "solve_components_s"):
            solved = solve_each("components", h_comp)
        # The basis shares the solver's options but the two it sets itself: it allows unreachable
        # states by construction, and reports to the study's callback.
        options = {k: v for k, v in getattr(problem.solver, "keywords", {}).items() if k not in ("allow_unreachable", "callback")}
        with _timed(timings, "solve_basis_s"):
            solved_basis = solve_all("boundary basis", lambda sub, cb: solve_basis(sub.passive, sub.q, sub.boundary, lam, **options,
                                                                                  callback=cb))  # fmt: skip
        hooks.components_solved(solved, solved_basis)
        components = {j: s.log_z for j, s in solved.items()}
        basis = {j: s.log_z for j, s in solved_basis.items()}
    else:
        components, basis = saved
    with _timed(timings, "compose_s"):
        log_w = {j: problem.kernel.log_weights(team, j, problem.components, problem.new) for j in subsystems}
        kernel_lz = {j: compose_log_z(components[j], log_w[j]) for j in subsystems}
    with _timed(timings, "compose_basis_s"):
        basis_lz = {j: compose_basis(basis[j], h_new[j], s.boundary, lam) for j, s in subsystems.items()}
    h_composed = {j: compose_final_cost(h_comp[j], log_w[j], lam) for j in subsystems}
    if solving:
        with _timed(timings, "resolve_new_s"):
            optimum = {j: s.log_z[0] for j, s in solve_each("resolve new", h_new).items()}
        direct = {j: s.log_z[0] for j, s in solve_each("direct composed", h_composed).items()}
    else:  # the boundary basis composes any final cost exactly: it stands in for the direct solves
        optimum = basis_lz
        direct = {j: compose_basis(basis[j], h_composed[j], s.boundary, lam) for j, s in subsystems.items()}

    def evaluate(sub, _) -> Tensor:
        value = evaluate_policy(kernel_lz[sub.central], sub.passive, sub.q, sub.boundary, h_new[sub.central], lam)
        hooks.evaluated(sub.central, value)
        return value.value[0]

    with _timed(timings, "evaluate_s"):
        on_new = each("policy evaluation", evaluate)
    results = {}
    for j, sub in subsystems.items():
        s0 = problem.start_state(j)
        v_opt, v_comp = -lam * optimum[j][s0].item(), on_new[j][s0].item()
        results[j] = SubsystemResult(
            list(sub.members), sub.q.numel(), int(sub.boundary.sum()), log_w[j].exp().tolist(),
            components[j][(slice(None), *s0)].tolist(), kernel_lz[j][s0].item(), max_abs_finite(kernel_lz[j], direct[j]),
            v_opt, v_comp, v_comp - v_opt, max_abs_finite(basis_lz[j], optimum[j]) if solving else None,
        )  # fmt: skip
    policies = {
        f"component_{f + 1}": TeamPolicy({j: components[j][f] for j in subsystems}, {j: h_comp[j][f] for j in subsystems}, targets)
        for f, targets in enumerate(problem.components)
    }
    policies["kernel_composite"] = TeamPolicy(kernel_lz, h_new, problem.new)
    policies["basis_composite"] = TeamPolicy(basis_lz, h_new, problem.new)
    if solving:
        policies["resolved_new"] = TeamPolicy(optimum, h_new, problem.new)
    with _timed(timings, "simulate_s"):
        summaries, samples = simulate_policies(problem, policies, episodes, max_steps, generator, progress)
    return DiscreteResult(results, summaries, policies, samples, components, kernel_lz, optimum, solved, solved_basis, timings)
