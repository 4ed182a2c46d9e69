"""Where train/desirability.py keeps its learned values, and how train/continuous.py reads them back.

A run of train/desirability.py writes ``learned/subsystem_<j>.pt`` (the ``F`` component heads of
subsystem ``j``) and, where trained, ``learned/conditioned_subsystem_<j>.pt`` (one target-conditioned
head); with ``learned.team.rounds = R`` the networks after each round on the team's own closed
loop go to ``learned/team_round_<r>/`` and train/continuous.py reads round ``R``'s. Loading checks
each checkpoint against the configured problem (the library's fingerprint), so ``learned_from=``
another problem's run is one clear line.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from torch_lsoc.continuous import DistanceFinalCost, TargetDistanceFinalCost
from torch_lsoc.continuous.learned import load_value_network
from torch_lsoc.studies import subsystem_models

from .config import ConfigError
from .results import RESULTS_NAME, read_results

LEARNED_DIR = "learned"


def checkpoint_path(run_dir: Path, central: int, conditioned: bool = False, team_round: int = 0) -> Path:
    """Subsystem ``central``'s checkpoint after the first training (``team_round=0``) or after round
    ``team_round`` on the team's own closed loop (``learned/team_round_<r>/``)."""
    folder = Path(run_dir) / LEARNED_DIR
    if team_round:
        folder = folder / f"team_round_{team_round}"
    return folder / f"{'conditioned_' if conditioned else ''}subsystem_{central}.pt"


def member_pattern(values, n_members: int, like: Tensor, key: str) -> Tensor:
    """A per-member pattern of state values repeated over the members of a subsystem."""
    out = torch.tensor(list(values), dtype=like.dtype, device=like.device)
    if out.shape != (like.shape[-1] // n_members,):
        raise ConfigError(f"{key} must give one value per member state coordinate ({like.shape[-1] // n_members}), got {list(values)}")
    return out.repeat(n_members)


def target_family(final_cost: DistanceFinalCost) -> TargetDistanceFinalCost | None:
    """The paper's final cost with the targets as an input, when every task shares ``(d, c, α)``
    (the tasks then differ in their targets only); ``None`` otherwise."""
    parts = (final_cost.scale, final_cost.offset, final_cost.bonus)
    if any(not bool((p == p[0]).all()) for p in parts):
        return None
    return TargetDistanceFinalCost(final_cost.n_members, *(p[0] for p in parts), nx_member=final_cost.nx_member,
                                   dtype=final_cost.targets.dtype, device=final_cost.targets.device)


def learned_run_config(run_dir: Path) -> dict:
    """The configuration of a finished train/desirability.py run (its results.json), or a :class:`ConfigError`."""
    path = Path(run_dir) / RESULTS_NAME
    if not path.exists():
        raise ConfigError(f"learned_from: {run_dir} has no {RESULTS_NAME}: not a finished run of train/desirability.py")
    try:
        config = read_results(path)["config"]
    except (ValueError, KeyError) as err:
        raise ConfigError(f"learned_from: {err}") from None
    if "learned" not in config:
        raise ConfigError(f"learned_from: {run_dir} is not a run of train/desirability.py (its config has no learned)")
    return config


def load_learned(run_dir: Path, exp, conditioned: bool = False) -> dict[int, object] | None:
    """``{central j: network}`` saved in ``run_dir``, each checked against ``exp``'s problem.

    ``conditioned``: the target-conditioned networks, or ``None`` when the run trained none.
    Raises :class:`ConfigError` naming the file and what differs.
    """
    models = subsystem_models(exp.graph, exp.dynamics, exp.noise)
    rounds = int(learned_run_config(run_dir)["learned"].get("team", {}).get("rounds", 0))  # the networks of the last round
    out = {}
    for j, (dynamics, noise) in models.items():
        path = checkpoint_path(run_dir, j, conditioned, rounds)
        if not path.exists():
            if conditioned:
                return None
            raise ConfigError(f"learned_from: {path} not found (train/desirability.py writes it)")
        final = target_family(exp.final[j]) if conditioned else exp.final[j]
        try:
            out[j] = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=exp.running[j], device=exp.starts.device)
        except (ValueError, FileNotFoundError) as err:
            raise ConfigError(f"learned_from: {err}") from None
    return out
