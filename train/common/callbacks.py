"""Hydra callbacks of the entry points (configs/*.yaml ``hydra.callbacks``).

:class:`RunDirectories` refuses another run's folder *before* Hydra writes its ``.hydra/`` into
it (the run itself claims the folder again, authoritatively: :mod:`common.rundir`), and records a
sweep's folder so that the launching process can name the jobs that did not finish.
"""

from __future__ import annotations

from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import AbortRun, ConfigError, SweepReport
from .overrides import check_known_keys
from .rundir import RunDirectoryError, check_run_dir, identity
from .sweep import SWEEP_CONFIG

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
        saved = sweep_dir / SWEEP_CONFIG
        if saved.exists():
            try:
                previous = OmegaConf.load(saved).hydra
                theirs = (previous.job.name, list(previous.overrides.task))
            except (OmegaConfBaseException, AttributeError):
                theirs = None
            ours = (config.hydra.job.name, list(config.hydra.overrides.task))
            if theirs != ours:
                shown = f"{theirs[0]}.py {' '.join(theirs[1])}" if theirs else "unreadable"
                raise AbortRun(RunDirectoryError(
                    f"sweep directory {sweep_dir} holds another sweep ({shown}): give this sweep its own folder (leave "
                    "hydra.sweep.dir at its default, which is unique per sweep) or remove that one"
                ))
        SweepReport.sweep_dirs.append(sweep_dir)
