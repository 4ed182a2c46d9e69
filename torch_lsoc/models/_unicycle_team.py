"""A team of unicycles on an agent graph with the paper's costs, built once for every user.

Subsystem ``j`` (agent ``j`` and its neighbours, in :meth:`AgentGraph.subsystems` order) gets
the running cost ``q_j = w_g (‖p_j − g‖ − d_j) + Σ_k w_p (‖p_j − p_k‖ − d_jk)`` over the pairs
``(j, k)`` of ``pairs`` inside it, the offsets ``d`` the start distances (the paper's
``d^max``; zero with ``offsets=False``), and the final cost of ``F`` component tasks, task ``f``
sending every member to target ``f``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import torch
from torch import Tensor

from .._graph import AgentGraph
from .._validate import check_like
from ..continuous import DistanceFinalCost, GoalDistanceCost, PairDistanceCost, SumCost
from ._unicycle import Unicycle

# The paper's weights and Example 2's final-cost scale (docs/continuous_experiment.md).
PAPER_GOAL_TERM = partial(GoalDistanceCost, weights=0.9)
PAPER_PAIR_TERM = partial(PairDistanceCost, weights=1.5)
PAPER_FINAL_COST = partial(DistanceFinalCost, scale=80.0)


def _plane_points(name: str, points: Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] == 0:
        raise ValueError(f"{name} must be [[x, y], ...] points in the plane, at least one, got shape {tuple(points.shape)}")
    if not bool(torch.isfinite(points).all()):
        raise ValueError(f"{name} must be finite, got {points.tolist()}")


def _plane_point(name: str, point: Tensor) -> None:
    if point.shape != (2,):
        raise ValueError(f"{name} must be one point (x, y): shape (2,), got {tuple(point.shape)}")
    if not bool(torch.isfinite(point).all()):
        raise ValueError(f"{name} must be finite, got {point.tolist()}")


@dataclass(frozen=True)
class UnicycleTeam:
    """Unicycles on ``graph`` with every subsystem's running cost and ``F``-task final costs.

    ``starts (N, 4)`` each agent's ``(x, y, v, φ)``; ``goal (2,)`` the running cost's goal, shared
    by every task (so Theorem 2 composes them); ``component_targets (F, 2)``; ``running {j: q_j}``;
    ``final {j: h_j}`` with ``h_j (…, M·4) -> (F, …)``. Build it with :meth:`build`.
    """

    graph: AgentGraph
    starts: Tensor
    goal: Tensor
    component_targets: Tensor
    running: dict[int, SumCost]
    final: dict[int, Any]
    final_cost: Callable[..., Any]

    @classmethod
    def build(
        cls,
        graph: AgentGraph,
        starts,
        goal,
        component_targets,
        *,
        pairs: Iterable[Sequence[int]] = (),
        goal_term: Callable[..., GoalDistanceCost] = PAPER_GOAL_TERM,
        pair_term: Callable[..., PairDistanceCost] = PAPER_PAIR_TERM,
        final_cost: Callable[..., Any] = PAPER_FINAL_COST,
        offsets: bool = True,
    ) -> UnicycleTeam:
        """The team; ``starts``, ``goal`` and ``component_targets`` are tensors (their dtype and
        device are the team's) or nested lists (torch's default dtype). ``goal_term``,
        ``pair_term`` and ``final_cost`` are the cost classes with their weights bound (the
        members, goal, offsets and targets are filled in here)."""
        if not isinstance(starts, Tensor):
            starts = torch.tensor(starts, dtype=torch.get_default_dtype())
        goal, targets = (v if isinstance(v, Tensor) else starts.new_tensor(v) for v in (goal, component_targets))
        for name, value in (("goal", goal), ("component_targets", targets)):
            check_like(value, name, starts.dtype, starts.device, "starts")
        if starts.shape != (graph.n_agents, Unicycle.nx):
            raise ValueError(f"starts must be one finite (x, y, v, φ) per agent: ({graph.n_agents}, 4), got {tuple(starts.shape)}")
        if not bool(torch.isfinite(starts).all()):
            raise ValueError(f"starts must be finite, got {starts.tolist()}")
        _plane_point("goal", goal)
        _plane_points("component_targets", targets)
        pairs = [tuple(int(a) for a in p) for p in pairs]
        unknown = [p for p in pairs if len(p) != 2 or not set(p) <= set(graph.agents) or p[0] == p[1]]
        if unknown:
            raise ValueError(f"pairs must be [j, k] of two agents of the graph (1..{graph.n_agents}), got {unknown}")
        # A pair term lives in the subsystems of its two agents: of two agents that are not
        # neighbours no subsystem has it, and a pair given twice would count twice.
        apart = [p for p in pairs if p[1] not in graph.neighbours(p[0])]
        if apart:
            raise ValueError(f"pairs {apart} join agents that are not neighbours in the graph: their distance term would be in no running cost")
        twice = sorted({tuple(sorted(p)) for p in pairs if sum(set(q) == set(p) for q in pairs) > 1})
        if twice:
            raise ValueError(f"pairs {twice} are given more than once ([j, k] and [k, j] are one pair): their distance term would count again")
        p0 = starts[:, :2]
        running, final = {}, {}
        for j, members in graph.subsystems().items():
            pos = {a: i for i, a in enumerate(members)}
            M = len(members)
            goal_offset = (p0[j - 1] - goal).norm() if offsets else 0.0
            terms = [goal_term(M, [pos[j]], goal[None], offsets=goal_offset, dtype=starts.dtype, device=starts.device)]
            for a, b in pairs:
                if j in (a, b) and {a, b} <= set(members):
                    k = b if j == a else a
                    pair_offset = (p0[j - 1] - p0[k - 1]).norm() if offsets else 0.0
                    terms.append(pair_term(M, [[pos[j], pos[k]]], offsets=pair_offset, dtype=starts.dtype, device=starts.device))
            running[j] = SumCost(*terms)
            final[j] = final_cost(targets.unsqueeze(1).expand(-1, M, 2), dtype=starts.dtype, device=starts.device)
        return cls(graph, starts, goal, targets, running, final, final_cost)

    @property
    def n_tasks(self) -> int:
        return self.component_targets.shape[0]

    def final_costs(self, targets: Tensor) -> dict[int, Any]:
        """``{j: h_j}`` of other tasks, task ``f`` sending every member to ``targets[f]`` ``(F', 2)``."""
        _plane_points("targets", targets)
        return {j: self.final_cost(targets.unsqueeze(1).expand(-1, len(members), 2), dtype=self.starts.dtype,
                                   device=self.starts.device)
                for j, members in self.graph.subsystems().items()}  # fmt: skip

    def kernel_log_weights(self, kernel: Callable[..., Tensor], new_target: Tensor) -> dict[int, Tensor]:
        """``{j: log w̃ (F,)}``: ``kernel(component_targets=, new_target=)`` on subsystem ``j``'s
        stacked targets, every member's component target against every member's new one."""
        check_like(new_target, "new_target", self.starts.dtype, self.starts.device, "the team's starts")
        _plane_point("new_target", new_target)
        return {j: kernel(component_targets=self.component_targets.repeat(1, len(members)),
                          new_target=new_target.repeat(len(members)))
                for j, members in self.graph.subsystems().items()}  # fmt: skip
