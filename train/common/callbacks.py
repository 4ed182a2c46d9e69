"""Hydra callbacks of the entry points (configs/*.yaml ``hydra.callbacks``).

:class:`RunDirectories` refuses another run's folder *before* Hydra writes its ``.hydra/`` into
it (the run itself claims the folder again, authoritatively: :mod:`common.rundir`), and a sweep
folder that holds another sweep (other overrides, sweeper settings or configuration: its jobs'
``.hydra/`` would be overwritten before each job refuses its folder), and records a sweep's
folder so that the launching process can name the jobs that did not finish.
"""

from __future__ import annotations

import json
from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import AbortRun, ConfigError, SweepReport
from .overrides import check_known_keys
from .results import write_atomic
from .rundir import RunDirectoryError, check_run_dir, differences, identity
from .sweep import OPTUNA_RESULTS, SWEEP_CONFIG

# Launcher keys without which a sweep cannot be submitted (Slurm's partition: `sinfo` lists them).
REQUIRED = {"hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher": ("partition",)}


def task_config(config: DictConfig) -> DictConfig:
    """The job's configuration without the ``hydra`` node (what the task function receives)."""
    return OmegaConf.masked_copy(config, [k for k in config if k != "hydra"])


def _refuse_unknown_keys(config: DictConfig) -> None:
    try:
        check_known_keys(config)
    except ConfigError as err:
        raise AbortRun(err) from None


def sweep_identity(config: DictConfig) -> dict:
    """What makes two sweeps the same, from a sweep's configuration (``multirun.yaml``): the entry
    point, its command line, the sweeper's settings (an Optuna search's seed and ranges) and the
    configuration its jobs start from (a config file edited since would give other jobs)."""
    hydra = config.hydra
    return json.loads(json.dumps({
        "entry": hydra.job.name, "overrides": list(hydra.overrides.task), "sweeper": OmegaConf.to_container(hydra.sweeper),
        "config": OmegaConf.to_container(task_config(config), enum_to_str=True),
    }, default=str))  # fmt: skip


def _another_sweep(sweep_dir: Path, theirs: dict | None, ours: dict) -> RunDirectoryError:
    if theirs is None:
        what = "its multirun.yaml is missing or unreadable"
    elif (theirs["entry"], theirs["overrides"]) != (ours["entry"], ours["overrides"]):
        what = f"{theirs['entry']}.py {' '.join(theirs['overrides'])}"
    elif theirs["sweeper"] != ours["sweeper"]:
        what = f"the same overrides, other sweeper settings: {differences(theirs['sweeper'], ours['sweeper'], 'hydra.sweeper.')}"
    else:
        what = f"the same overrides, another configuration (a config file changed since?): {differences(theirs['config'], ours['config'])}"
    return RunDirectoryError(
        f"sweep directory {sweep_dir} holds another sweep ({what}): give this sweep its own folder (leave "
        "hydra.sweep.dir at its default, which is unique per sweep) or remove that one"
    )


class RunDirectories(Callback):
    """See the module doc.

    Args:
        entry: the entry point's name (``discrete`` for train/discrete.py), as its runs claim folders.
    """

    def __init__(self, entry: str):
        self.entry = entry

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        _refuse_unknown_keys(config)  # before Hydra writes .hydra/ (the task checks again, in sweeps too)
        try:
            ours = identity(self.entry, task_config(config))
        except OmegaConfBaseException:
            return  # an interpolation that needs the running job (${hydra:...}): the run's own claim decides
        try:
            check_run_dir(Path(str(config.hydra.run.dir)), ours)
        except RunDirectoryError as err:
            raise AbortRun(err) from None

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        _refuse_unknown_keys(config)  # a key every job would have, before any job starts
        unset = [key for key in REQUIRED.get(str(config.hydra.launcher.get("_target_")), ()) if config.hydra.launcher.get(key) is None]
        if unset:  # before any job is submitted
            raise AbortRun(ConfigError(
                f"hydra.launcher: {', '.join(unset)} must be set for this launcher: give "
                + " ".join(f"hydra.launcher.{key}=..." for key in unset) + " on the command line (configs/hydra/launcher/)"
            ))
        sweep_dir = Path(str(config.hydra.sweep.dir))
        saved, ours = sweep_dir / SWEEP_CONFIG, sweep_identity(config)
        if saved.exists():
            try:
                theirs = sweep_identity(OmegaConf.load(saved))
            except (OmegaConfBaseException, AttributeError):
                theirs = None
            if theirs != ours:
                raise AbortRun(_another_sweep(sweep_dir, theirs, ours))
        elif next(sweep_dir.glob("**/.hydra/hydra.yaml"), None) or (sweep_dir / OPTUNA_RESULTS).exists():
            raise AbortRun(_another_sweep(sweep_dir, None, ours))
        else:  # Hydra's basic sweeper writes the same file; the Optuna sweeper none, so the next sweep has this
            write_atomic(saved, OmegaConf.to_yaml(config))
        SweepReport.sweep_dirs.append(sweep_dir)
