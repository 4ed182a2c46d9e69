"""bench/discrete.py --quick runs and prints one JSON line with every section it measures."""

import math

from .conftest import quick_json_line


def test_quick_bench_prints_one_json_line():
    out = quick_json_line("discrete")
    assert out["quick"] is True and len(out["load_avg_1_5_15_min_start"]) == 3
    paper = out["paper_3_agents"]
    assert paper["ratio_baseline_over_ours_auto"] > 0
    # Both sides stop at tolerances that bound the absolute log change by < 1e-10 on the compared states.
    assert paper["max_abs_log_z_diff_vs_baseline"] < 1e-9
    batch = out["batch"]
    assert batch["F"] == 16 and batch["ratio_F1_over_per_task_batched"] > 0 and batch["max_rel_log_z_diff_task0"] < 1e-10
    # Two product paths (stencil and dense matmul) on one batch: their roundings differ, within tol.
    assert 0 < batch["factors"]["max_rel_log_z_diff"] < 1e-10
    for method in ("fixed_point", "krylov", "auto"):
        entry = out["slow_mixing"][method]
        assert entry["converged"] and math.isfinite(entry["time_s"])
