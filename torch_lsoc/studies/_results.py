"""Typed results of the continuous study: frozen dataclasses whose ``as_dict`` is what results.json holds."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from ..continuous import TeamTrajectory

# Fields a mode has only where they mean something: left out of its dict when None.
_OPTIONAL = ("disturbance", "offline_weights", "mixing")


@dataclass(frozen=True)
class ModeResult:
    """One closed-loop mode over its seeds.

    ``task``: ``component_<f>`` or ``new``; ``kernel``: the composite's kernel (``None`` for a
    component); ``disturbance``: ``fresh`` or ``recorded`` (replayed modes only);
    ``offline_weights``: what an offline composite mixes with; ``terminal_error`` and
    ``terminal_error_max``: per agent (``"1"``, ``"2"``, …) the mean and worst distance to its
    target at ``t_f``; ``success_rate``: the share of seeds with every agent within the radius.
    """

    task: str
    kernel: str | None
    success_rate: float
    terminal_error: dict[str, float]
    terminal_error_max: dict[str, float]
    total_cost: float
    mean_ess: float | None
    rollouts_per_s: float | None
    time_s: float
    seeds: int
    disturbance: str | None = None
    offline_weights: str | None = None
    mixing: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        head = {"task": self.task, "kernel": self.kernel}
        head.update({k: getattr(self, k) for k in ("disturbance", "offline_weights") if getattr(self, k) is not None})
        body = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("task", "kernel", *_OPTIONAL)}
        tail = {} if self.mixing is None else {"mixing": self.mixing}
        return {**head, **body, **tail}


def mode_result(
    traj: TeamTrajectory, targets: Tensor, cost: Tensor, seconds: float, radius: float, rollouts: int | None,
    *, task: str, kernel: str | None, **extra,
) -> ModeResult:  # fmt: skip
    """A mode's numbers from its team run ``traj`` (``E`` episodes), ``targets (N, 2)`` and each
    episode's ``cost (E,)``."""
    agents = range(1, traj.states.shape[-2] + 1)
    error = torch.linalg.vector_norm(traj.states[-1, ..., :2] - targets, dim=-1)  # (E, N)
    ess = traj.ess[torch.isfinite(traj.ess)]
    return ModeResult(
        task=task, kernel=kernel,
        success_rate=(error < radius).all(-1).double().mean().item(),
        terminal_error={str(a): error[:, a - 1].mean().item() for a in agents},
        terminal_error_max={str(a): error[:, a - 1].max().item() for a in agents},
        total_cost=cost.mean().item(),
        mean_ess=ess.mean().item() if ess.numel() else None,
        rollouts_per_s=None if rollouts is None else rollouts / seconds,
        time_s=seconds, seeds=error.shape[0], **extra,
    )  # fmt: skip


@dataclass(frozen=True)
class OpenLoopReference:
    """What time-indexed replay can reach under the plant's disturbance (see :func:`open_loop_reference`)."""

    straight_line_success: float
    along_track_sd: float
    along_track_bound: float
    episodes: int

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class ContinuousResult:
    """Every mode of one run, the kernel weights, the open-loop references and the timings.

    ``weights {kernel: {j: w̃ (F,)}}``; ``conditioned_grid`` where the run had a target-conditioned value.
    """

    modes: dict[str, ModeResult]
    weights: dict[str, dict[str, list[float]]]
    open_loop_reference: dict[str, OpenLoopReference]
    timings: dict[str, float]
    trajectories: dict[str, TeamTrajectory]
    targets: dict[str, Tensor]
    conditioned_grid: dict[str, Any] | None = None

    def as_dict(self, config: dict[str, Any] | None = None) -> dict[str, Any]:
        """results.json's keys, with the run's ``config`` where given."""
        out = {
            "modes": {name: m.as_dict() for name, m in self.modes.items()},
            "weights": self.weights,
            "open_loop_reference": {name: r.as_dict() for name, r in self.open_loop_reference.items()},
            "timings": self.timings,
        }
        if config is not None:
            out["config"] = config
        if self.conditioned_grid is not None:
            out["learned_conditioned_grid"] = self.conditioned_grid
        return out


def along_track_bound(sd: float, radius: float, n_agents: int) -> float:
    """The chance that ``n_agents`` independent along-track errors of s.d. ``sd`` all stay inside ``radius``."""
    return math.erf(radius / (sd * math.sqrt(2))) ** n_agents if sd > 0 else 1.0
