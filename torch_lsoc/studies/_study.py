"""One run of the continuous study: every mode, the open-loop references, one typed result."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ._continuous import OPEN_LOOP_EPISODES, ContinuousProblem, ModeRuns, open_loop_reference, sampled_modes
from ._learned import learned_modes
from ._results import ContinuousResult
from ._streams import NoiseStreams


def continuous_study(
    problem: ContinuousProblem, *, episodes: int, radius: float, streams: NoiseStreams, recordings_dir: Path | None = None,
    sampled: bool = True, learned: dict[str, Any] | None = None, progress: bool = True,
) -> ContinuousResult:  # fmt: skip
    """Run every mode of ``problem`` over ``episodes`` parallel episodes.

    ``sampled``: the path-integral modes (their recordings saved under ``recordings_dir``);
    ``learned``: ``{"networks": {j: value}, "conditioned": {j: value} or None, "box": (low, high)}``
    adds the learned modes. Success: every agent within ``radius`` of its target at ``t_f``.
    """
    if not sampled and learned is None:
        raise ValueError("a study needs the sampled modes or learned values: nothing to run")
    if sampled and recordings_dir is None:
        raise ValueError("the sampled modes save their recordings: give recordings_dir")
    fresh = streams.fresh_plant_noise(problem.n_steps, episodes, problem.graph.n_agents, problem.dynamics.nu, problem.starts.dtype)
    runs = ModeRuns()
    if sampled:
        runs = sampled_modes(problem, episodes, radius, streams, fresh, Path(recordings_dir), progress=progress)
    grid = None
    if learned is not None:
        found, grid = learned_modes(problem, episodes, radius, fresh, learned["networks"], learned.get("conditioned"), learned.get("box"))
        runs.update(found)
    weights = {k: {str(j): w.exp().tolist() for j, w in lw.items()} for k, lw in problem.log_weights.items()}
    tasks = [*(f"component_{f + 1}" for f in range(problem.n_tasks)), "new"]
    open_loop = {task: open_loop_reference(problem, problem.targets_of(task), radius, OPEN_LOOP_EPISODES, streams) for task in tasks}
    return ContinuousResult(runs.modes, weights, open_loop, runs.timings, runs.trajectories, runs.targets, grid)
