"""A Hydra sweep's job list, read back from its folder, and the jobs that did not finish.

Hydra's basic sweeper saves the sweep's configuration as ``multirun.yaml``, and every job its own
as ``JOB_DIR/.hydra/``, whatever the launcher (basic, joblib, Ray, submitit: they only change where
a job runs); a job finished when its folder holds ``results.json`` (the last file a run writes).
A job that failed holds ``failed.txt`` with its one-line error instead. The basic sweeper's jobs
are its expansion of the overrides; the Optuna sweeper's are its ``n_trials`` trials, whose
overrides only the trials' own folders know, and it writes the best one to
``optimization_results.yaml`` (and no ``multirun.yaml``: :class:`common.callbacks.RunDirectories`
writes it, as it does for every sweeper, to know the sweep again).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .results import FAILED_NAME, RESULTS_NAME

SWEEP_CONFIG = "multirun.yaml"
BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"
OPTUNA_SWEEPER = "hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper"
OPTUNA_RESULTS = "optimization_results.yaml"


@dataclass(frozen=True)
class Job:
    """Job ``number`` of a sweep and its overrides (what Hydra's ``hydra.job.num`` and
    ``.hydra/overrides.yaml`` say)."""

    number: int
    overrides: tuple[str, ...]

    def label(self) -> str:
        return f"job {self.number} ({' '.join(self.overrides)})"


@dataclass(frozen=True)
class Unfinished:
    """A job without ``results.json``: its folder (None if it never started) and its error, if it recorded one."""

    job: Job
    path: Path | None
    error: str | None

    def describe(self) -> str:
        if self.error:
            return f"{self.job.label()} failed: {self.error}"
        if self.path is None:
            return f"{self.job.label()} never started"
        return f"{self.job.label()} has no {RESULTS_NAME} (killed, or still running)"


def sweep_jobs(sweep_dir: Path) -> list[Job] | None:
    """Every job the sweep in ``sweep_dir`` launches, in job order; None when its sweeper is
    neither Hydra's basic one (whose expansion of ``multirun.yaml`` this repeats) nor the Optuna
    sweeper (whose ``n_trials`` every trial's hydra.yaml holds), or when ``sweep_dir`` has no
    ``multirun.yaml`` and is no Optuna sweep (e.g. a folder of single runs)."""
    path = Path(sweep_dir) / SWEEP_CONFIG
    from_a_job = not path.exists()
    if from_a_job:  # a sweep from before the callback wrote one: each trial's own hydra.yaml names it
        path = next(Path(sweep_dir).glob("*/.hydra/hydra.yaml"), None)
        if path is None:
            return None
    try:
        config = OmegaConf.load(path)
        hydra = config.hydra
        sweeper = OmegaConf.select(hydra, "sweeper._target_")
        if sweeper == OPTUNA_SWEEPER:
            return _trials(sweep_dir, int(hydra.sweeper.n_trials))
        if sweeper != BASIC_SWEEPER or from_a_job:
            return None  # a job's (or a single run's) hydra.yaml holds its own overrides, not the sweep's
        params = OmegaConf.to_container(hydra.sweeper.params, resolve=False) if hydra.sweeper.get("params") else {}
        arguments = [f"{k}={v}" for k, v in params.items()] + list(OmegaConf.to_container(hydra.overrides.task))
        # The basic sweeper's own expansion (one batch: max_batch_size None), as it launched the jobs.
        (batch,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(arguments), None)
    except (OmegaConfBaseException, HydraException, AttributeError, ValueError):
        return None  # e.g. a glob sweep over config groups, which needs Hydra's config loader
    return [Job(i, tuple(overrides)) for i, overrides in enumerate(batch)]


def _trials(sweep_dir: Path, n_trials: int) -> list[Job]:
    """The Optuna sweep's trials 0..n_trials-1, with the overrides of those that started."""
    dirs = job_dirs(sweep_dir)
    jobs = []
    for number in range(n_trials):
        overrides_path = dirs[number] / ".hydra" / "overrides.yaml" if number in dirs else None
        overrides = OmegaConf.load(overrides_path) if overrides_path is not None and overrides_path.exists() else [f"trial {number}"]
        jobs.append(Job(number, tuple(str(o) for o in overrides)))
    return jobs


def _own_overrides(job_dir: Path) -> tuple[str, ...]:
    """A started job's overrides (its ``.hydra/overrides.yaml``; empty where it cannot be read)."""
    try:
        return tuple(str(o) for o in OmegaConf.load(Path(job_dir) / ".hydra" / "overrides.yaml"))
    except (OSError, OmegaConfBaseException, TypeError):
        return ()


def optuna_best(sweep_dir: Path) -> dict | None:
    """``{"best_params": {...}, "best_value": x}`` of a finished Optuna sweep; None for any other folder."""
    path = Path(sweep_dir) / OPTUNA_RESULTS
    if not path.exists():
        return None
    try:
        best = OmegaConf.to_container(OmegaConf.load(path))
    except OmegaConfBaseException as err:
        raise ValueError(f"{path} cannot be read ({err}): the sweep was interrupted while writing it") from None
    if not isinstance(best, dict) or "best_value" not in best:
        raise ValueError(f"{path} is not an Optuna sweep's result (no best_value)")
    return best


def job_dirs(sweep_dir: Path) -> dict[int, Path]:
    """``{hydra.job.num: folder}`` of every job that started under ``sweep_dir``."""
    out = {}
    for hydra_yaml in Path(sweep_dir).glob("**/.hydra/hydra.yaml"):
        try:
            number = OmegaConf.select(OmegaConf.load(hydra_yaml), "hydra.job.num")
        except OmegaConfBaseException:
            continue
        if isinstance(number, int):
            out[number] = hydra_yaml.parent.parent
    return out


def unfinished_jobs(sweep_dir: Path) -> list[Unfinished] | None:
    """The sweep's jobs whose folder has no ``results.json``, in job order. Where the job list
    cannot be rebuilt (a glob over config groups), the jobs that started, each with its own
    overrides: a job that failed or was killed is still named, one that never started cannot be;
    None where no job started either."""
    jobs = sweep_jobs(sweep_dir)
    dirs = job_dirs(sweep_dir)
    if jobs is None:
        if not dirs:
            return None
        jobs = [Job(number, _own_overrides(dirs[number])) for number in sorted(dirs)]
    out = []
    for job in jobs:
        path = dirs.get(job.number)
        if path is not None and (path / RESULTS_NAME).exists():
            continue
        failed = path / FAILED_NAME if path is not None else None
        error = failed.read_text().strip() if failed is not None and failed.exists() else None
        out.append(Unfinished(job, path, error))
    return out
