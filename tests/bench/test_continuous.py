"""bench/continuous.py --quick runs both controllers side by side and prints one JSON line."""

import math

from .conftest import quick_json_line


def test_quick_bench_prints_one_json_line_of_ratios():
    out = quick_json_line("continuous")
    assert out["bench"] == "continuous" and out["quick"] is True and out["dtype"] == "float64"
    assert isinstance(out["keep_freed_memory"], bool)
    for key in ("f1_ratio_theirs_over_ours", "f8_ratio_theirs_over_ours"):
        assert out[key] > 0 and out["experiment_defaults"][key] > 0 and out["consecutive_calls"][key] > 0
    assert out["consecutive_calls"]["calls_in_a_row"] == 5
    loop = out["closed_loop"]
    assert loop["seeds"] == 5 and math.isfinite(loop["ours_mean_cost"]) and math.isfinite(loop["theirs_mean_cost"])
    low, high = loop["ratio_ci95"]  # a percentile bootstrap: it need not hold the point estimate
    assert 0 < low <= high and loop["ratio_ours_over_theirs"] > 0
