"""Where train/desirability.py keeps its learned values, and how train/continuous.py reads them back.

A run of train/desirability.py writes ``learned/subsystem_<j>.pt`` (the ``F`` component heads of
subsystem ``j``) and, where trained, ``learned/conditioned_subsystem_<j>.pt`` (one target-conditioned
head); with ``learned.team.rounds = R`` the networks after each round on the team's own closed
loop go to ``learned/team_round_<r>/`` and train/continuous.py reads round ``R``'s, or, with
``learned.team_closed_loop.steps > 0``, the networks after that last stage in ``learned/team_closed_loop/``. Loading checks
each checkpoint against the configured problem (the library's fingerprint), so ``learned_from=``
another problem's run is one clear line; a run in another dtype is loaded cast to the configured one.
"""

from __future__ import annotations

import math
from pathlib import Path

from torch_lsoc import studies
from torch_lsoc.continuous.learned import load_value_network
from torch_lsoc.studies import subsystem_models, target_family

from .config import ConfigError
from .results import RESULTS_NAME, read_results

LEARNED_DIR = "learned"


def checkpoint_path(run_dir: Path, central: int, conditioned: bool = False, team_round: int = 0) -> Path:
    """Subsystem ``central``'s checkpoint in ``run_dir`` (see :func:`torch_lsoc.studies.checkpoint_path`)."""
    return studies.checkpoint_path(Path(run_dir) / LEARNED_DIR, central, conditioned, team_round)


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
    learned = learned_run_config(run_dir)["learned"]
    rounds = int((learned.get("team") or {}).get("rounds", 0))  # the networks of the last round (team: null, none)
    closed_loop = int((learned.get("team_closed_loop") or {}).get("steps", 0)) > 0  # or of the team closed-loop stage after it
    out = {}
    for j, (dynamics, noise) in models.items():
        path = (studies.closed_loop_checkpoint(Path(run_dir) / LEARNED_DIR, j, conditioned) if closed_loop
                else checkpoint_path(run_dir, j, conditioned, rounds))
        if not path.exists():
            if conditioned:
                return None
            raise ConfigError(f"learned_from: {path} not found (train/desirability.py writes it)")
        final = target_family(exp.final[j]) if conditioned else exp.final[j]
        try:  # in the configured dtype: a float64 run's networks serve a float32 problem, cast
            out[j] = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=exp.running[j],
                                        device=exp.starts.device, dtype=exp.starts.dtype)  # fmt: skip
        except (ValueError, TypeError, FileNotFoundError) as err:
            raise ConfigError(f"learned_from: {err}") from None
        # The checkpoint holds its own t_f, which load_value_network takes: a value of another final
        # time is another problem, whose closed loop would leave the network's time range part way.
        if not math.isclose(out[j].t_final, exp.duration, rel_tol=1e-9):
            raise ConfigError(f"learned_from: {path} was trained for duration = {out[j].t_final:g}, this run's is {exp.duration:g}: "
                              f"run with the duration (and quick) of that run, or train for this one")
    return out
