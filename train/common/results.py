"""``results.json``: written atomically, read back from every run of a sweep, flattened to columns."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from omegaconf import OmegaConf

from torch_lsoc.discrete import write_atomic as library_write_atomic

RESULTS_NAME = "results.json"
FAILED_NAME = "failed.txt"  # a sweep job's one-line error, in its run folder (common.config writes it)


def jsonable(value):
    """``value`` with tensors, numpy scalars and tuples made JSON types; non-finite floats -> None."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (the library's
    :func:`torch_lsoc.discrete.write_atomic`): a reader or a crash never sees half a file."""
    return write_bytes_atomic(path, lambda f: f.write(text.encode()))


def write_bytes_atomic(path: Path, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(file)`` on a temporary binary file that then replaces ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    library_write_atomic(path, write)
    return path


def write_results(run_dir: Path, results: Mapping) -> Path:
    """``run_dir/results.json``, atomically, strict JSON (no NaN/Infinity tokens)."""
    return write_atomic(Path(run_dir) / RESULTS_NAME, json.dumps(jsonable(results), indent=2, allow_nan=False) + "\n")


def flatten(tree, prefix: str = "", skip: tuple[str, ...] = ()) -> dict[str, float]:
    """Numeric leaves of a nested dict/list as ``{"a.b.0": value}``; subtrees named in ``skip``
    are left out."""
    out: dict[str, float] = {}
    items = tree.items() if isinstance(tree, Mapping) else enumerate(tree) if isinstance(tree, list) else None
    if items is None:
        if isinstance(tree, (int, float)) and not isinstance(tree, bool):
            out[prefix] = float(tree)
        return out
    for key, value in items:
        if str(key) in skip:
            continue
        out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key), skip))
    return out


@dataclass(frozen=True)
class Run:
    """One run of a sweep: its folder, its ``results.json`` and its command-line overrides."""

    path: Path
    results: dict
    overrides: dict[str, str]

    @property
    def config(self) -> dict:
        """The configuration the run recorded in its own ``results.json`` (what it really ran with)."""
        return self.results.get("config") or {}


def read_results(path: Path) -> dict:
    """``results.json`` at ``path``; a file that is not a JSON object is a ``ValueError`` naming it."""
    try:
        results = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}): it is truncated or damaged; run that job again or remove it") from None
    if not isinstance(results, dict):
        raise ValueError(f"{path} is not a results.json (its JSON is a {type(results).__name__}, not an object)")
    return results


def load_runs(sweep_dir: Path) -> list[Run]:
    """Every run under ``sweep_dir`` that finished (has ``results.json``), in job order.

    Overrides come from Hydra's ``.hydra/overrides.yaml`` beside each ``results.json``; the values
    a summary shows come from the run's own ``results.json`` (:func:`swept_values`).
    """
    runs = []
    for results_path in Path(sweep_dir).rglob(RESULTS_NAME):
        overrides_path = results_path.parent / ".hydra" / "overrides.yaml"
        lines = list(OmegaConf.load(overrides_path)) if overrides_path.exists() else []
        overrides = dict(line.split("=", 1) for line in lines if "=" in line)
        runs.append(Run(results_path.parent, read_results(results_path), overrides))
    return sorted(runs, key=lambda run: _natural_key(run.path.relative_to(sweep_dir)))


def _natural_key(path: Path) -> tuple:
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in path.parts)


def config_leaves(config, prefix: str = "") -> dict[str, str]:
    """``{"a.b": compact JSON}`` of a recorded configuration; lists are one leaf (``[1,4]``)."""
    if isinstance(config, Mapping) and config:
        out = {}
        for key, value in config.items():
            out.update(config_leaves(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: config if isinstance(config, str) else json.dumps(config, separators=(",", ":"))}


def swept(runs: list[Run]) -> list[str]:
    """The configuration keys whose values differ between runs (from each run's own
    ``results.json``, never from folder names or override files), in first-seen order."""
    leaves = [config_leaves(run.config) for run in runs]
    keys = list(dict.fromkeys(k for leaf in leaves for k in leaf))
    return [k for k in keys if len({leaf.get(k) for leaf in leaves}) > 1]


def swept_values(run: Run, keys: list[str]) -> dict[str, str]:
    """The run's own values of the swept ``keys`` (empty where its configuration has no such key)."""
    leaves = config_leaves(run.config)
    return {k: leaves.get(k, "") for k in keys}


def objective(results: Mapping, key: str) -> float:
    """The number a sweeper optimises: the value at dotted ``key`` in a run's ``results.json``.

    A ``*`` part matches every key at that level and the matched values are summed
    (``subsystems.*.gap``: the gap summed over subsystems). A key that names nothing numeric is a
    ``ValueError`` naming the keys there; a ``null`` (a non-finite number, see :func:`jsonable`) is NaN.
    """
    values = _objective_values(jsonable(results), key.split("."), key)
    return math.fsum(values)


def _objective_values(tree, parts: list[str], key: str) -> list[float]:
    if not parts:
        if tree is None:
            return [math.nan]
        if isinstance(tree, (int, float)) and not isinstance(tree, bool):
            return [float(tree)]
        raise ValueError(f"objective: {key!r} names a {type(tree).__name__}, not a number, in results.json")
    head, rest = parts[0], parts[1:]
    if isinstance(tree, list):
        tree = {str(i): v for i, v in enumerate(tree)}
    if not isinstance(tree, Mapping):
        raise ValueError(f"objective: {key!r} goes below a number in results.json at {head!r}")
    if head == "*":
        if not tree:
            raise ValueError(f"objective: {key!r}: '*' matches nothing in results.json (an empty subtree)")
        return [v for child in tree.values() for v in _objective_values(child, rest, key)]
    if head not in tree:
        raise ValueError(f"objective: {key!r} names nothing in results.json: no {head!r} among {sorted(tree)}")
    return _objective_values(tree[head], rest, key)
