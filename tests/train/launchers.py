"""Helpers for the launcher tests: one 4-job sweep of the tiny discrete experiment, and the check
that two sweeps' results agree job by job."""

from __future__ import annotations

import json
import math
from pathlib import Path

from .conftest import TINY

# Four jobs that differ in the kernel (their weights and gaps differ), each with its own episodes.
SWEEP = [*TINY, "kernel=row_column", "kernel.precision=[1,1],[1,4],[4,1],[0.5,2]", "episodes=8", "progress=false"]
# Deterministic values agree to this (the same float64 solves in another process, maybe with
# another thread count); integers, strings and success rates (the same seeded episodes) exactly.
RTOL = 1e-12
# Printed summaries of numbers compared above (a GMRES residual near 1e-19 differs in its digits).
SUMMARIES = ("detail",)


def job_results(sweep_dir: Path) -> dict[int, dict]:
    """``{job number: results.json without its timings}`` of every job under ``sweep_dir``."""
    out = {}
    for path in Path(sweep_dir).glob("*/results.json"):
        results = json.loads(path.read_text())
        results.pop("timings")
        out[int(path.parent.name)] = results
    return out


def differences(a, b, where: str = "") -> list[str]:
    """Where two results trees differ beyond :data:`RTOL` (numbers) or at all (anything else)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where}: keys {sorted(a)} != {sorted(b)}"]
        return [d for k in a if k not in SUMMARIES for d in differences(a[k], b[k], f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in differences(x, y, f"{where}.{i}")]
    if isinstance(a, float) and isinstance(b, float):
        return [] if math.isclose(a, b, rel_tol=RTOL, abs_tol=RTOL) else [f"{where}: {a!r} != {b!r}"]
    return [] if a == b and type(a) is type(b) else [f"{where}: {a!r} != {b!r}"]


def assert_same_sweep(reference: Path, other: Path) -> None:
    expected, got = job_results(reference), job_results(other)
    assert sorted(got) == sorted(expected) == [0, 1, 2, 3], (sorted(expected), sorted(got))
    for job in expected:
        assert expected[job]["config"]["kernel"]["precision"] == got[job]["config"]["kernel"]["precision"]
        assert not differences(expected[job], got[job]), (job, differences(expected[job], got[job])[:5])
