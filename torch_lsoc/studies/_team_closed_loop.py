"""The last training stage: every subsystem's network together, on the team's own closed-loop cost.

After the first training (and any rounds), all of a kind's networks (the components' or the
target-conditioned ones) train together with :class:`~torch_lsoc.continuous.learned.TeamClosedLoopTrainer`:
team paths from the episode's start (perturbed by ``starts.start_noise``), every agent on its own
subsystem's network, the sum of the subsystems' costs minimised through every agent's control,
plus each network's path loss on the same paths. The conditioned networks' paths each follow a
target drawn from their box. The stage writes its state to ``team_closed_loop/state_<kind>.pt``
(resumed from there) and the networks to ``team_closed_loop/`` (:func:`closed_loop_checkpoint`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..continuous.learned import BoxTasks, GaussianStarts, TeamClosedLoopTrainer, TrainingDiverged, save_checkpoint
from ._continuous import ContinuousProblem

STAGE_DIR = "team_closed_loop"


@dataclass(frozen=True)
class TeamClosedLoop:
    """The stage's optimisation steps, team paths per step, and Adam's cosine schedule from ``lr`` to ``lr_final``."""

    steps: int
    paths: int
    lr: float
    lr_final: float

    def check(self) -> None:
        """Clear errors before any training (``steps = 0``: no stage)."""
        for key in ("steps", "paths"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key == "steps" else 1):
                raise ValueError(f"team_closed_loop.{key} must be a {'non-negative' if key == 'steps' else 'positive'} integer, got {value!r}")
        if not (self.lr > 0 and self.lr_final > 0):
            raise ValueError(f"team_closed_loop.lr and lr_final must be positive, got {self.lr} and {self.lr_final}")


def closed_loop_checkpoint(folder: Path, central: int, conditioned: bool = False) -> Path:
    """Subsystem ``central``'s network after the stage."""
    return Path(folder) / STAGE_DIR / f"{'conditioned_' if conditioned else ''}subsystem_{central}.pt"


def team_closed_loop_stage(problem: ContinuousProblem, spec, networks: dict, conditioned: bool, folder: Path,
                           callback, progress: bool) -> dict:  # fmt: skip
    """Train ``networks`` (``{j: network}``, one kind) in place; returns the stage's record for results.json."""
    stage = spec.team_closed_loop
    like = problem.starts
    noise = torch.as_tensor(list(spec.starts.start_noise), dtype=like.dtype, device=like.device).repeat(problem.graph.n_agents)
    tasks = BoxTasks(*spec.conditioned, dtype=like.dtype, device=like.device) if conditioned else None
    kind = "conditioned" if conditioned else "components"
    trainer = TeamClosedLoopTrainer(
        problem.graph, problem.dynamics, problem.noise, networks, problem.running, GaussianStarts(like.flatten(), noise),
        steps=stage.steps, paths=stage.paths, lr=stage.lr, lr_final=stage.lr_final, clip=spec.training.clip, dt=spec.training.dt,
        quadrature=spec.training.quadrature, tasks=tasks, seed=spec.training.seed + 7000 + int(conditioned), checkpoint=Path(folder) / STAGE_DIR / f"state_{kind}.pt",
        checkpoint_every=spec.training.checkpoint_every, callback=lambda step, record: callback(kind, step, record))  # fmt: skip
    start = time.perf_counter()
    try:
        history = trainer.train(progress=progress)
    except TrainingDiverged as err:
        raise TrainingDiverged(f"{kind} (team closed loop): {err}") from None
    for j, network in networks.items():
        dynamics, model_noise = trainer.models[j]
        save_checkpoint(closed_loop_checkpoint(folder, j, conditioned), network, dynamics=dynamics, noise=model_noise,
                        running_cost=problem.running[j])  # fmt: skip
    return {"steps": stage.steps, "paths": stage.paths, "train_s": history.seconds, "wall_s": time.perf_counter() - start,
            "loss": history.loss, "cost": {str(j): v for j, v in history.cost.items()},
            "residual": {str(j): v for j, v in history.residual.items()}}  # fmt: skip
