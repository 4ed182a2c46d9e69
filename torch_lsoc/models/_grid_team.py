"""Teams of agents on a grid world, factorised into subsystems by an :class:`AgentGraph`.

Builds, for each central agent, the joint pieces of its first-exit problem: the Kronecker passive
operator, the running cost ``q_j (S_1..S_k)`` from cost terms, the boundary (every member on one
of its goal cells) and final costs ``h = κ Σ_members ‖x_a - x_a^d‖₁`` for given targets.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from .._compose import kernel_log_weights
from .._graph import AgentGraph, agent_id
from .._validate import check_positive_float
from ..discrete import KroneckerPassive
from ._grid import GridWorld


def member_view(values: Tensor, position: int, k: int) -> Tensor:
    """``(S,)`` per-cell values broadcast along joint axis ``position`` of a ``k``-member state."""
    shape = [1] * k
    shape[position] = values.shape[0]
    return values.reshape(shape)


class GridPairDistanceCost:
    """``weight · (|r_i - r_j| + |c_i - c_j|)`` between two member agents (Manhattan coupling)."""

    def __init__(self, weight: float, agents: Sequence[int]):
        agents = tuple(agent_id(a, "GridPairDistanceCost names agent") for a in agents)
        if len(set(agents)) != 2 or len(agents) != 2:
            raise ValueError(f"GridPairDistanceCost couples two different agents, got {list(agents)}")
        self.weight, self.agents = float(weight), agents

    def __call__(self, grid: GridWorld, members: tuple[int, ...], dtype, device) -> Tensor:
        missing = [a for a in self.agents if a not in members]
        if missing:
            raise ValueError(f"GridPairDistanceCost{self.agents} names agents {missing} outside the subsystem {members}")
        coords = grid.coordinates(dtype, device)
        i, j = (members.index(a) for a in self.agents)
        k = len(members)
        diff = sum((member_view(coords[:, d], i, k) - member_view(coords[:, d], j, k)).abs() for d in range(2))
        return self.weight * diff


class GridObstacleCost:
    """``weight · Π_a o(x_a)`` with ``o = obstacle`` on obstacle cells and ``free`` elsewhere.

    The product runs over ``agents`` (default: every member of the subsystem).
    """

    def __init__(self, weight: float = 1.0, obstacle: float = 50.0, free: float = 2.5, agents: Sequence[int] | None = None):
        self.weight, self.obstacle, self.free = float(weight), float(obstacle), float(free)
        self.agents = None if agents is None else tuple(agent_id(a, "GridObstacleCost names agent") for a in agents)

    def __call__(self, grid: GridWorld, members: tuple[int, ...], dtype, device) -> Tensor:
        agents = members if self.agents is None else self.agents
        missing = [a for a in agents if a not in members]
        if missing:
            raise ValueError(f"GridObstacleCost names agents {missing} outside the subsystem {members}")
        mask = grid.obstacle_mask(device)
        # Built in dtype: torch.where of two Python floats is float32, which rounds 0.1 in a float64 team.
        o = torch.full(mask.shape, self.free, dtype=dtype, device=device).masked_fill_(mask, self.obstacle)
        k = len(members)
        out = torch.ones((1,) * k, dtype=dtype, device=device)
        for a in agents:
            out = out * member_view(o, members.index(a), k)
        return self.weight * out


@dataclass(frozen=True)
class Subsystem:
    """The joint first-exit pieces of one factorial subsystem.

    Attributes:
        central: the central agent's id; ``members`` the member ids in joint-axis order.
        passive: joint passive operator, state shape ``(S,)*k``.
        q: ``(S,)*k`` running cost; ``boundary``: ``(S,)*k`` bool.
    """

    central: int
    members: tuple[int, ...]
    passive: KroneckerPassive
    q: Tensor
    boundary: Tensor


class SolveSize(NamedTuple):
    """A subsystem's solves: ``bytes`` (a lower bound), its ``central`` agent and ``members``, its
    ``joint`` states and ``n_boundary`` basis tasks."""

    bytes: int
    central: int
    members: tuple[int, ...]
    joint: int
    n_boundary: int


def _checked_term(term, grid: GridWorld, members: tuple[int, ...], central: int, dtype, device):
    """A cost term's value, a number or a tensor with one axis per member (size 1 or ``S``): an
    ``(S,)`` term of a 2-member subsystem would broadcast along the last member's axis alone."""
    value = term(grid, members, dtype, device)
    if isinstance(value, Tensor) and value.ndim > 0:
        k, n = len(members), grid.n_cells
        if value.ndim != k or any(size not in (1, n) for size in value.shape):
            raise ValueError(
                f"running-cost term {term!r} of subsystem {central} (members {list(members)}) gave shape {tuple(value.shape)}: "
                f"it must have one axis per member, each of size 1 or {n} (see member_view)"
            )
    return value


class GridTeam:
    """A team of agents on one grid world with shared passive wind.

    Args:
        grid: the world.
        graph: the agent graph.
        goals: ``{agent: [cells]}`` goal cells (1-based) of every agent, none of them an obstacle.
        costs: ``{central agent: [cost terms]}`` running-cost terms of each subsystem.
        dtype, device: of every tensor built (torch's default dtype without one).
    """

    def __init__(
        self,
        grid: GridWorld,
        graph: AgentGraph,
        goals: Mapping[int, Iterable[Iterable[int]]],
        costs: Mapping[int, Sequence],
        dtype: torch.dtype | None = None,
        device=None,
    ):
        dtype = dtype or torch.get_default_dtype()
        self.grid, self.graph, self.dtype, self.device = grid, graph, dtype, device
        goals = {agent_id(a, "goal cells name agent"): [grid.check_cell(c, f"goal cell of agent {a}") for c in cells] for a, cells in goals.items()}
        costs = {agent_id(a, "running costs name agent"): terms for a, terms in costs.items()}
        for a, terms in costs.items():
            if not isinstance(terms, Sequence) or not all(map(callable, terms)):
                raise ValueError(f"running costs of agent {a} must be a list of cost terms (callables), got {terms!r}")
        for agents, what in ((goals, "goal cells"), (costs, "running costs")):
            missing = sorted(set(graph.agents) - set(agents))
            extra = sorted(set(agents) - set(graph.agents))
            if missing or extra:
                raise ValueError(f"{what} must be given for agents {list(graph.agents)}: missing {missing}, unknown {extra}")
        for a, cells in goals.items():
            for cell in cells:
                if cell in grid.obstacles:
                    # The subsystem stops where every member is on a goal cell, so an obstacle there
                    # would be charged only while another member is off its goals.
                    raise ValueError(f"goal cell {list(cell)} of agent {a} is an obstacle: move the obstacle or the goal")
        self.goals = goals
        factor = grid.wind_factor(dtype, device)
        self.subsystems: dict[int, Subsystem] = {}
        for central, members in graph.subsystems().items():
            k = len(members)
            q = torch.zeros((grid.n_cells,) * k, dtype=dtype, device=device)
            for term in costs[central]:
                q = q + _checked_term(term, grid, members, central, dtype, device)
            boundary = torch.ones((1,) * k, dtype=torch.bool, device=device)
            for axis, a in enumerate(members):
                boundary = boundary & member_view(self.goal_mask(a), axis, k)
            self.subsystems[central] = Subsystem(central, members, KroneckerPassive([factor] * k), q, boundary.expand(q.shape).clone())

    def goal_mask(self, agent: int) -> Tensor:
        """``(S,)`` bool, True on the goal cells of ``agent``."""
        mask = torch.zeros(self.grid.n_cells, dtype=torch.bool, device=self.device)
        for cell in self.goals[agent]:
            mask[self.grid.index(cell)] = True
        return mask

    def check_targets(self, targets: Mapping[int, Iterable[int]], what: str = "targets") -> dict[int, tuple[int, int]]:
        """Validate ``{agent: cell}`` (every agent, each on one of its goal cells)."""
        targets = {agent_id(a, f"{what} name agent"): self.grid.check_cell(c, f"target of agent {a}") for a, c in targets.items()}
        if set(targets) != set(self.graph.agents):
            raise ValueError(f"{what} must name agents {list(self.graph.agents)}, got {sorted(targets)}")
        for a, cell in targets.items():
            if cell not in self.goals[a]:
                raise ValueError(f"{what}: {list(cell)} is not a goal cell of agent {a} (goal cells {[list(c) for c in self.goals[a]]})")
        return targets

    def final_cost(self, central: int, targets: Mapping[int, Iterable[int]], kappa: float) -> Tensor:
        """``(S,)*k`` final cost ``κ Σ_members ‖x_a - x_a^d‖₁`` of subsystem ``central``; ``κ`` finite and positive."""
        targets = self.check_targets(targets)
        kappa = check_positive_float("kappa", kappa)
        members = self.subsystems[central].members
        coords = self.grid.coordinates(self.dtype, self.device)
        k = len(members)
        total = torch.zeros((1,) * k, dtype=self.dtype, device=self.device)
        for axis, a in enumerate(members):
            dist = (coords - coords.new_tensor(targets[a])).abs().sum(1)
            total = total + member_view(dist, axis, k)
        return kappa * total.expand((self.grid.n_cells,) * k)

    def kappa_below_step_cost(self, kappa: float) -> dict[int, float]:
        """``{j: the least running cost of subsystem j's interior}`` where ``κ`` does not exceed it.

        ``κ`` must exceed one step's running cost, or stopping on a wrong goal cell (``κ`` per cell
        of distance) costs less than the step that would reach the target."""
        low = {}
        for j, sub in self.subsystems.items():
            interior = sub.q[~sub.boundary]
            if interior.numel() and kappa <= (q_min := interior.min().item()):
                low[j] = q_min
        return low

    @staticmethod
    def largest_solve(grid: GridWorld, graph: AgentGraph, goals: Mapping[int, Iterable], n_tasks: int, dtype: torch.dtype) -> SolveSize:
        """The largest subsystem's solves, before anything is built: a lower bound on their bytes.

        A batched solve of ``n`` tasks holds its final costs, boundary values, iterate and next
        iterate, ``4n`` joint tensors, and a study keeps the components' and the basis's ``log_z``.
        """
        itemsize = torch.finfo(dtype).bits // 8
        sizes = []
        for central, members in graph.subsystems().items():
            joint = grid.n_cells ** len(members)
            # Distinct cells: a goal given twice is one boundary cell (GridTeam's goal mask).
            n_boundary = math.prod(max(1, len({tuple(c) for c in goals.get(a, ())})) for a in members)
            sizes.append(SolveSize(joint * itemsize * (4 * n_boundary + 5 * n_tasks), central, members, joint, n_boundary))
        return max(sizes, key=lambda size: size.bytes)

    def stacked_target(self, central: int, targets: Mapping[int, Iterable[int]], dtype=None) -> Tensor:
        """``(2k,)`` the members' target cells ``(r, c)`` stacked in member order."""
        members = self.subsystems[central].members
        return torch.tensor([v for a in members for v in targets[a]], dtype=dtype or self.dtype, device=self.device)


class TargetKernel:
    """Gaussian kernel weights of component tasks for a new task of a :class:`GridTeam` (docs/discrete_experiment.md).

    ``w̄_f = exp(-½ (x^d - x^{d,f})ᵀ P (x^d - x^{d,f}))`` on a subsystem's stacked ``(2k,)`` targets.

    Args:
        precision: a positive scalar (``P = precision · I``), or one value per cell coordinate
            ``(row, col)``, repeated for every member of the subsystem's stacked targets.
    """

    def __init__(self, precision):
        try:
            values = torch.as_tensor(precision, dtype=torch.float64).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"precision must be a positive scalar or a (row, col) pair, got {precision!r}") from None
        if values.numel() not in (1, 2) or not bool(torch.isfinite(values).all()) or bool((values <= 0).any()):
            raise ValueError(f"precision must be a positive scalar or a (row, col) pair, got {values.tolist()}")
        self.precision = values

    def log_weights(
        self, team: GridTeam, central: int, components: Sequence[Mapping[int, Iterable[int]]], new: Mapping[int, Iterable[int]]
    ) -> Tensor:
        """``(F,)`` normalised log-weights of the ``F`` component targets for the ``new`` targets.

        Each is ``{agent: cell}`` for every agent, on one of its goal cells (as :meth:`GridTeam.final_cost` takes).
        """
        if not components:
            raise ValueError("components: give at least one component task")
        components = [team.check_targets(c, f"components[{i}]") for i, c in enumerate(components)]
        new = team.check_targets(new, "new")
        targets = torch.stack([team.stacked_target(central, c) for c in components])
        k = len(team.subsystems[central].members)
        precision = self.precision.to(targets)
        precision = precision.repeat(k) if precision.numel() == 2 else precision[0]
        return kernel_log_weights(targets, team.stacked_target(central, new), precision)
