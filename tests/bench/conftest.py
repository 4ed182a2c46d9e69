"""Helpers for the bench smoke tests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def quick_json_line(name: str) -> dict:
    """``bench/<name>.py --quick``'s output, checked to be exactly one JSON line, parsed."""
    done = subprocess.run([sys.executable, str(ROOT / "bench" / f"{name}.py"), "--quick"], capture_output=True, text=True,
                          timeout=600, check=True)  # fmt: skip
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout
    return json.loads(lines[0])
