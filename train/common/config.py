"""Configuration errors as one line, checked instantiation, and the Hydra command-line wrapper.

A run validates its whole configuration before any work; what it cannot run is a
:class:`ConfigError`. :func:`run_hydra` reports those, and Hydra's own composition errors
(misspelt keys, unknown options, bad override syntax), as one line on stderr with exit code 2.
A full disk is one line too (exit code 1). In a sweep (``-m``) a failing job does not stop the
others: each failure is one line as it happens, and at the end the sweep names its unfinished
jobs and exits with code 1.
"""

from __future__ import annotations

import errno
import functools
import inspect
import math
import os
import signal
import sys
import threading
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException, InstantiationException
from hydra.types import RunMode
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .results import FAILED_NAME, objective, write_atomic
from .sweep import unfinished_jobs

EXIT_CONFIG_ERROR = 2
EXIT_RUN_FAILED = 1  # a full disk, or sweep jobs that did not finish
TRAIN_DIR = str(Path(__file__).resolve().parent.parent)  # train/: where the entry points and common/ live
# Lines of Hydra/OmegaConf messages that repeat what the first line says, and where the rest of
# a message is bookkeeping.
_NOISE = ("full_key:", "object_type=", "reference_type=", "Set the environment variable HYDRA_FULL_ERROR")
_TAIL = "Config search path:"
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)

# ${pid:} in the default run and sweep folders: with sub-second time, unique per run. Cached like
# Hydra's ${now:}, so a sweep's jobs (other processes, with the joblib launcher) see the parent's.
if not OmegaConf.has_resolver("pid"):
    OmegaConf.register_new_resolver("pid", os.getpid, use_cache=True)


class ConfigError(ValueError):
    """A configuration the experiment cannot run; the message names the config key."""


class AbortRun(BaseException):
    """Stops a run from a Hydra callback, before the job writes anything (Hydra's callbacks catch
    and only warn about an ``Exception``); :func:`run_hydra` reports ``error`` as one line."""

    def __init__(self, error: ConfigError):
        super().__init__(str(error))
        self.error = error


class ConfigWarning(UserWarning):
    """A configuration that runs but may not do what was meant; :func:`run_hydra` prints it as one line."""


@contextmanager
def config_errors(key: str | None, names: dict[str, str] | None = None) -> Iterator[None]:
    """Turn the ``ValueError``/``TypeError`` a library call raises into a :class:`ConfigError`,
    prefixed with the config ``key`` (None: the message names it already; ending in ``.``: the
    message starts with a key below it). ``names`` maps the
    call's argument names to config keys: a message that starts with an argument's name is
    given the key's name instead (the library names what is wrong, the entry point where it is set)."""
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        message = str(err)
        for argument, config_key in (names or {}).items():
            if message.startswith(f"{argument} "):
                raise ConfigError(config_key + message[len(argument):]) from None
        if key is None:
            raise ConfigError(message) from None
        # A key ending in "." is the parent of the names the message starts with ("learned." + "region.low ...").
        raise ConfigError(f"{key}{message}" if key.endswith(".") else f"{key}: {message}") from None


def instantiate(node, key: str, *, target: bool = True, **kwargs):
    """``hydra.utils.instantiate(node)`` to plain containers; failures become a :class:`ConfigError`.

    ``target``: ``node`` must be a ``_target_`` node (Hydra returns any other mapping as a plain
    dict, which the run would misread: e.g. a deleted group, ``~world``, left only the keys an
    experiment sets). A ``_partial_`` node's keywords are bound to the target's signature now, so
    a misspelt argument fails here rather than at the first call.
    """
    if target and not (OmegaConf.is_dict(node) and "_target_" in node):
        what = f"the keys {sorted(map(str, node))}" if OmegaConf.is_dict(node) else f"{OmegaConf.to_container(node) if OmegaConf.is_config(node) else node!r}"
        raise ConfigError(f"{key}: needs a _target_ node (one of the configs of its group, see --cfg job), got {what}")
    try:
        obj = hydra.utils.instantiate(node, _convert_="all", **kwargs)
    except InstantiationException as err:
        raise ConfigError(f"{key}: {one_line(err.__cause__ or err)}") from None
    if isinstance(obj, functools.partial):
        with config_errors(key):
            inspect.signature(obj.func).bind_partial(*obj.args, **obj.keywords)
    return obj


def one_line(err: BaseException) -> str:
    """An exception and its causes as one line, without Hydra's and OmegaConf's bookkeeping lines."""
    parts: list[str] = []
    while err is not None:
        lines = (line.strip() for line in str(err).split(_TAIL)[0].splitlines())
        text = " ".join(line for line in lines if line and not line.startswith(_NOISE))
        if text and text not in parts:
            parts.append(text)
        err = err.__cause__
    return ": ".join(parts)


def _describe(err: BaseException) -> tuple[str, int] | None:
    """``(one line, exit code)`` for the errors a user fixes from the message; None for the rest (bugs)."""
    if isinstance(err, ConfigError):
        return str(err), EXIT_CONFIG_ERROR
    if isinstance(err, OSError) and err.errno in _DISK_FULL:
        where = f" writing {err.filename}" if err.filename else ""
        return (
            f"the disk is full ({os.strerror(err.errno)}{where}): free space, or point hydra.run.dir / hydra.sweep.dir "
            "at another disk, and run again; the files already written are whole (they are written atomically)",
            EXIT_RUN_FAILED,
        )
    return None


def _terminate(signum, frame) -> None:
    # SystemExit unwinds like an exception: atomic writers remove their temporary files.
    raise SystemExit(128 + signum)


@contextmanager
def _one_line_warnings() -> Iterator[None]:
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, ConfigWarning):
            sys.stderr.write(f"warning: {message}\n")
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


class SweepReport:
    """What a sweep's jobs did, for the end of :func:`run_hydra`: its folder (set by
    :class:`common.callbacks.RunDirectories` in the launching process) and the jobs that failed here."""

    sweep_dirs: list[Path] = []
    failed: dict[int, str] = {}

    @classmethod
    def reset(cls) -> None:
        cls.sweep_dirs, cls.failed = [], {}


def _job_failed(err: BaseException, message: str | None) -> None:
    """A sweep job's failure: one line now, ``failed.txt`` in its folder, and the tally."""
    hydra_cfg = HydraConfig.get()
    number, overrides = hydra_cfg.job.num, " ".join(hydra_cfg.overrides.task)
    if message is None:  # not one of ours: the trace is what there is to go on
        traceback.print_exception(err)
        message = one_line(err) or type(err).__name__
    sys.stderr.write(f"error: job {number} ({overrides}): {message}\n")
    from .rundir import RunDirectoryError  # rundir imports this module

    if not isinstance(err, RunDirectoryError):  # never write into another run's folder
        try:
            write_atomic(Path(hydra_cfg.runtime.output_dir) / FAILED_NAME, message + "\n")
        except OSError:
            pass  # e.g. the disk is full: the tally below still names the job
    SweepReport.failed[number] = message


def _report_sweep() -> int:
    """Name the sweep's unfinished jobs on stderr; the exit code (0 when every job finished)."""
    lines = {}
    for sweep_dir in SweepReport.sweep_dirs:
        for item in unfinished_jobs(sweep_dir) or []:
            lines[item.job.number] = item.describe()
    for number, message in SweepReport.failed.items():
        lines.setdefault(number, f"job {number} failed: {message}")
    if not lines:
        return 0
    where = ", ".join(map(str, SweepReport.sweep_dirs)) or "the sweep"
    sys.stderr.write(f"error: {len(lines)} job(s) of {where} did not finish: {'; '.join(lines[n] for n in sorted(lines))}\n")
    return EXIT_RUN_FAILED


def run_hydra(task_function: Callable, *, config_path: str, config_name: str) -> None:
    """Run ``task_function`` as a Hydra app on ``sys.argv``, configuration errors as one line.

    A :class:`ConfigError` from the task, and Hydra's own composition errors, go to stderr as one
    line and exit with code 2 (no traceback); a full disk likewise with code 1. Hydra prints
    composition errors with a stack trace and exits 1 unless ``HYDRA_FULL_ERROR`` is set, when it
    raises them: it is set for the call. A user who sets ``HYDRA_FULL_ERROR=1`` gets Hydra's full
    traces, as usual. In a sweep every job runs whatever the others do (see the module doc).
    SIGTERM ends the process as an exception would (exit code 143), so no temporary file is left.

    Args:
        config_path: absolute (the task is wrapped here, so Hydra cannot place a relative one).
    """
    from .overrides import (  # they import this module
        check_brace_expanded,
        check_integer_keys,
        check_known_keys,
        check_overrides,
        integer_key_hint,
    )

    user_wants_traces = os.environ.get("HYDRA_FULL_ERROR") == "1"

    def fail(err: BaseException, line: str | None = None, code: int = EXIT_CONFIG_ERROR) -> None:
        if user_wants_traces:
            raise err
        sys.stderr.write(f"error: {line or one_line(err)}\n")
        sys.exit(code)

    @functools.wraps(task_function)
    def task(cfg):
        multirun = HydraConfig.get().mode == RunMode.MULTIRUN
        try:
            check_integer_keys(cfg)
            check_known_keys(cfg)
            return task_function(cfg)
        except Exception as err:
            described = _describe(err)
            if multirun:
                _job_failed(err, described and described[0])
                return None  # the Optuna sweeper records a trial that returns no number as failed, and goes on
            if described is None:
                raise
            # Exiting here, not raising, keeps Hydra from logging the failed job as well.
            fail(err, *described)

    args = sys.argv[1:]
    _export_train_path()
    try:
        check_brace_expanded(args)
        check_overrides(args, config_path)
    except ConfigError as err:
        fail(err)
    app = hydra.main(config_path=config_path, config_name=config_name, version_base="1.3")(task)
    previous = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    in_main_thread = threading.current_thread() is threading.main_thread()  # signal.signal works there only
    previous_handler = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    SweepReport.reset()
    try:
        with _one_line_warnings():
            app()
    except AbortRun as stop:  # raised before the job, by the run-directory callback
        fail(stop.error)
    except (HydraException, OmegaConfBaseException) as err:
        fail(err, integer_key_hint(err, args))
    finally:
        if previous is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = previous
        if in_main_thread:  # a handler not set from Python reads as None: the default then
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous_handler is None else previous_handler)
    code = _report_sweep()
    if code:
        sys.exit(code)


def _export_train_path() -> None:
    """Put train/ on ``PYTHONPATH`` for the processes a launcher starts (submitit, a local Ray).

    Those launchers pickle the task function and unpickle it in a new interpreter, where it
    imports ``common`` as the entry point did; the entry point found it beside itself, a new
    process finds it only on ``PYTHONPATH``. (A Ray cluster started beforehand gets it from the
    launcher config's ``runtime_env``.)
    """
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if TRAIN_DIR not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([TRAIN_DIR, *paths])


def task_objective(results: dict, key: str) -> float | None:
    """:func:`common.results.objective` of a finished run, what its task returns to the sweeper.

    Where ``key`` names no number of these results (e.g. the default names a mode this run left
    out), or the number is not finite, a one-line warning says so and the task returns None: the
    run itself is fine and its results.json is written; an Optuna search records the trial as failed.
    """
    try:
        value = objective(results, key)
    except ValueError as err:
        warnings.warn(f"{err}: the task returns no objective (set objective=KEY to one of its numbers)", ConfigWarning, stacklevel=2)
        return None
    if not math.isfinite(value):
        warnings.warn(f"objective: {key} is {value} in this run's results.json, which no search can rank: the task returns none",
                      ConfigWarning, stacklevel=2)
        return None
    return value


# Torch generators take seeds in [-2**63, 2**64); below 2**63 a seed is the same int64 everywhere.
SEED_LIMIT = 2**63


def check_seed(seed: int, derived: Mapping[str, int] | None = None, key: str = "seed") -> None:
    """Refuse a ``seed`` that is negative or not below :data:`SEED_LIMIT`, and one that gives a stream
    derived from it (``{what: its seed}``, e.g. from :meth:`torch_lsoc.studies.NoiseStreams.seed_of`)
    a seed not below it: a :class:`ConfigError` naming ``key``, before the run makes its first generator."""
    if not 0 <= seed < SEED_LIMIT:
        raise ConfigError(f"{key} must be an integer in [0, 2**63), got {seed}")
    for what, value in (derived or {}).items():
        if not 0 <= value < SEED_LIMIT:
            raise ConfigError(f"{key}: {key}={seed} gives the {what} the seed {value}, and every seed must be below 2**63: use a smaller {key}")


def usable_device(name: str):
    """``torch.device(name)`` where a tensor can be made on it; else a :class:`ConfigError` naming ``device``."""
    import torch  # here: the config helpers load without torch

    try:
        device = torch.empty(0, device=name).device
    except Exception as err:  # RuntimeError or AssertionError, depending on the device
        raise ConfigError(f"device: {name!r} is not usable here ({str(err).splitlines()[0]})") from None
    if device.type == "meta":  # its tensors have shapes and no values: the first number read fails deep in a run
        raise ConfigError(f"device: {name!r} holds no values (tensors of shapes only), so nothing can run on it: give cpu or cuda")
    return device


def explicit_keys() -> list[str]:
    """The config keys given on the command line of the running Hydra job (``+key``/``~key`` as ``key``)."""
    from .overrides import override_key  # here: overrides imports this module

    return [override_key(word) for word in HydraConfig.get().overrides.task]
