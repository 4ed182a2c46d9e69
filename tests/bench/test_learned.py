"""bench/learned.py --quick runs and prints one JSON line with every measurement (no accuracy claims)."""

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_quick_bench_prints_one_json_line_of_every_measurement():
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "learned.py"), "--quick"], capture_output=True, text=True, timeout=600, check=True)
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    assert out["machine"]["quick"] is True
    for name in ("brownian_n1", "brownian_n10", "brownian_n100", "lq_riccati", "mixture_2d"):
        entry = out[name]
        assert all(math.isfinite(entry[k]) and entry[k] >= 0 for k in ("control_rel_l2", "value_rel_rms", "cost_ratio", "train_s"))
        low, high = entry["cost_ratio_ci95"]
        assert low <= entry["cost_ratio"] <= high
    assert out["speed"]["ratio"] > 0 and out["speed"]["K"] == 64
