"""A run directory belongs to one run.

A run claims its directory before it writes anything: ``run.lock`` records the run's resolved
configuration (its identity) and is held with an exclusive ``flock`` while the run is alive.
Another run — a different configuration, or the same one still running — is refused with one
line. The same configuration again (a re-run after a kill, or on purpose) may take the directory
back: it first removes what the previous attempt may have left half done (``results.json``, the
failure note of a sweep job, atomic writers' ``.NAME.*.tmp`` files), so a run killed part way
never looks finished, and its tensorboard run, which the run logs anew (unless it is
``resumable``: train/desirability.py continues its checkpoints and its tensorboard run).
``results.json`` is the last file a run writes.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from .config import ConfigError
from .results import FAILED_NAME, RESULTS_NAME

try:
    import fcntl
except ImportError:  # Windows: no flock; the configuration check still holds
    fcntl = None

LOCK_NAME = "run.lock"
# What a run leaves in its directory besides Hydra's .hydra/ and log: another run's results.
TENSORBOARD_DIR = "tensorboard"
RESULT_ENTRIES = (RESULTS_NAME, "components", "recordings", "learned", "figures", TENSORBOARD_DIR)
# Keys that change how a run looks, not what it computes: a re-run may differ in them.
COSMETIC_KEYS = ("progress",)


class RunDirectoryError(ConfigError):
    """The run directory belongs to another run (the message names it and the fix)."""


def identity(entry: str, cfg: DictConfig | Mapping) -> dict:
    """What makes two runs the same run: the entry point and the resolved configuration, in the
    JSON form ``run.lock`` stores (integer keys become strings)."""
    config = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True) if isinstance(cfg, DictConfig) else dict(cfg)
    kept = {k: v for k, v in config.items() if k not in COSMETIC_KEYS}
    return json.loads(json.dumps({"entry": entry, "config": kept}, default=str))


def _same(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _flat(tree, prefix: str = "") -> dict[str, object]:
    if isinstance(tree, Mapping) and tree:
        out = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: tree}


def _differences(theirs: dict, ours: dict) -> str:
    if theirs.get("entry") != ours["entry"]:
        return f"it is a run of train/{theirs.get('entry')}.py"
    return f"its configuration differs ({differences(theirs.get('config', {}), ours['config'])})"


def differences(theirs: Mapping, ours: Mapping, prefix: str = "") -> str:
    """The first keys in which two nested dicts differ, in words (``prefix`` before each key)."""
    a, b = _flat(theirs), _flat(ours)
    keys = [k for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
    shown = "; ".join(f"{prefix}{k}: {json.dumps(a.get(k))} there, {json.dumps(b.get(k))} here" for k in keys[:3])
    return shown + ("; ..." if len(keys) > 3 else "")


def _read_lock(path: Path) -> dict | None:
    try:
        owner = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def _refuse(run_dir: Path, why: str) -> RunDirectoryError:
    return RunDirectoryError(
        f"run directory {run_dir} {why}: give this run its own folder (leave hydra.run.dir / hydra.sweep.dir at their "
        "defaults, which are unique per run) or remove that one"
    )


def check_run_dir(run_dir: Path, ours: dict) -> None:
    """Raise :class:`RunDirectoryError` if ``run_dir`` holds another run's results (see the module doc).

    Safe to call before Hydra writes into ``run_dir`` (its ``.hydra/`` of the other run survives).
    """
    run_dir = Path(run_dir)
    lock = run_dir / LOCK_NAME
    owner = _read_lock(lock) if lock.exists() else None
    if owner is not None:
        if not _same({k: owner.get(k) for k in ("entry", "config")}, ours):
            raise _refuse(run_dir, f"holds the results of another run ({_differences(owner, ours)})")
        return
    present = sorted(name for name in RESULT_ENTRIES if (run_dir / name).exists())
    if present:
        raise _refuse(run_dir, f"already holds {', '.join(present)} of a run that did not record its configuration")


def _lock_exclusively(fd: int, run_dir: Path) -> None:
    if fcntl is None:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        owner = _read_lock(run_dir / LOCK_NAME) or {}
        raise _refuse(
            run_dir, f"is in use by a run still going (pid {owner.get('pid', '?')} on {owner.get('host', '?')}, "
            f"started {owner.get('started', '?')})"
        ) from None


def remove_leftovers(run_dir: Path, resumable: bool = False) -> list[Path]:
    """Remove what an earlier attempt of this run may have left: ``results.json`` (it is written
    last, so it belongs to that attempt), a sweep job's failure note, ``.NAME.*.tmp`` files of
    interrupted atomic writes anywhere below ``run_dir``, and (unless ``resumable``) its
    ``tensorboard/`` folder, whose event files would stand beside this attempt's. Returns the removed paths."""
    removed = [p for p in (run_dir / RESULTS_NAME, run_dir / FAILED_NAME) if p.exists()]
    removed += [p for p in run_dir.rglob(".*.tmp") if p.is_file()]
    for path in removed:
        path.unlink(missing_ok=True)
    if not resumable and (run_dir / TENSORBOARD_DIR).is_dir():
        shutil.rmtree(run_dir / TENSORBOARD_DIR)
        removed.append(run_dir / TENSORBOARD_DIR)
    return removed


@contextmanager
def claimed(run_dir: Path, ours: dict, resumable: bool = False) -> Iterator[Path]:
    """Hold ``run_dir`` for this run (see the module doc); released when the block ends.
    ``resumable``: the run continues an earlier attempt's work, its tensorboard run included."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        _lock_exclusively(fd, run_dir)
        check_run_dir(run_dir, ours)
        record = {**ours, "pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        # Written in place: the flock is on this inode. A crash between truncate and write leaves
        # an empty lock, and then the folder's results decide (check_run_dir).
        data = (json.dumps(record, indent=1) + "\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
        remove_leftovers(run_dir, resumable)
        yield run_dir
    finally:
        os.close(fd)  # releases the flock
