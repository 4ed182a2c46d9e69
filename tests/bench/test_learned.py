"""bench/learned.py --quick runs and prints one JSON line with every measurement (no accuracy claims)."""

import math

from .conftest import quick_json_line


def test_quick_bench_prints_one_json_line_of_every_measurement():
    out = quick_json_line("learned")
    assert out["machine"]["quick"] is True
    for name in ("brownian_n1", "brownian_n10", "brownian_n100", "lq_riccati", "mixture_2d"):
        entry = out[name]
        assert all(math.isfinite(entry[k]) and entry[k] >= 0 for k in ("control_rel_l2", "value_rel_rms", "cost_ratio", "train_s"))
        low, high = entry["cost_ratio_ci95"]
        assert low <= entry["cost_ratio"] <= high
    assert out["speed"]["ratio"] > 0 and out["speed"]["K"] == 64
