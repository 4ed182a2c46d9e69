"""An Optuna search through Hydra's sweeper: every trial returns its run's objective, the sweeper's
best trial is the best of them, a failed trial does not stop the search, and train/summarize.py
shows the trials and the best one. ``common.results.objective`` against hand-summed values."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math
import os
import re

import pytest
from omegaconf import OmegaConf

from .conftest import TINY, load_entry_point, main_in_process, without_figures

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_optuna_sweeper") is None, reason="needs the Optuna sweeper (the dev extra)"
)
TRIALS = 4


def search(sweep_dir, *overrides: str) -> tuple[int, str]:
    """The discrete precision search on the tiny experiment: ``(exit code, stderr)``."""
    stderr = io.StringIO()
    with pytest.MonkeyPatch.context() as monkeypatch, contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stderr):
        without_figures(monkeypatch)
        monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))
        code = main_in_process("discrete", "-m", "hydra/sweeper=discrete_precision", *TINY, "episodes=4", "progress=false",
                               f"hydra.sweeper.n_trials={TRIALS}", f"hydra.sweep.dir={sweep_dir}", *overrides)  # fmt: skip
    return code, stderr.getvalue()


def total_gap(results: dict) -> float:
    return sum(sub["gap"] for sub in results["subsystems"].values())


def test_the_search_returns_each_trials_gap_and_finds_the_smallest(tmp_path, capsys):
    code, stderr = search(tmp_path)
    assert code == 0, stderr
    trials = {int(p.parent.name): json.loads(p.read_text()) for p in tmp_path.glob("*/results.json")}
    assert sorted(trials) == list(range(TRIALS))
    for results in trials.values():
        assert results["config"]["kernel"]["_target_"].endswith("TargetKernel")
        row, col = results["config"]["kernel"]["precision"]
        assert row == 1.0 and 0.25 <= col <= 64
    best = OmegaConf.load(tmp_path / "optimization_results.yaml")
    gaps = {n: total_gap(r) for n, r in trials.items()}
    assert best.best_value == min(gaps.values())  # the values the tasks returned, exactly
    best_trial = min(gaps, key=gaps.get)
    assert best.best_params["kernel.precision.1"] == trials[best_trial]["config"]["kernel"]["precision"][1]
    load_entry_point("summarize").main([str(tmp_path)])
    out = capsys.readouterr().out
    assert f"best trial: {best_trial} (kernel.precision.1=" in out
    assert (tmp_path / "trials.png").stat().st_size > 0


def test_a_failed_trial_is_named_and_the_search_goes_on(tmp_path, capsys):
    # Negative column precisions, which the kernel refuses, in 60 % of the range (trials 0 and 3 with seed 0).
    code, stderr = search(tmp_path, "kernel.precision.1=interval(-6,4)")
    failed = sorted(int(p.parent.name) for p in tmp_path.glob("*/failed.txt"))
    finished = sorted(int(p.parent.name) for p in tmp_path.glob("*/results.json"))
    assert failed and finished and sorted(failed + finished) == list(range(TRIALS)), stderr
    assert code == 1 and f"{len(failed)} job(s) of {tmp_path} did not finish" in stderr
    best = OmegaConf.load(tmp_path / "optimization_results.yaml")
    assert best.best_params["kernel.precision.1"] > 0
    with pytest.raises(SystemExit) as exit_info:
        load_entry_point("summarize").main([str(tmp_path)])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert all(f"job {n} (" in err for n in failed) and "precision must be" in err, err


def test_objective_sums_over_a_star_and_names_what_is_missing():
    from common.results import objective

    results = {"subsystems": {"1": {"gap": 0.5}, "2": {"gap": 2.25}}, "modes": {"a": {"success_rate": 0.4, "x": [1.0, 3.0]}}}
    assert objective(results, "subsystems.*.gap") == 2.75
    assert objective(results, "modes.a.success_rate") == 0.4
    assert objective(results, "modes.a.x.1") == 3.0
    assert objective(results, "modes.*.x.*") == 4.0
    assert math.isnan(objective({"a": float("inf")}, "a"))  # results.json writes a non-finite number as null
    with pytest.raises(ValueError, match=r"no 'b' among \['a'\]"):
        objective({"a": 1.0}, "b")
    with pytest.raises(ValueError, match="names a dict, not a number"):
        objective(results, "modes.a")


def test_another_search_into_the_folder_of_one_is_refused_before_hydra_writes_into_it(tmp_path):
    code, stderr = search(tmp_path)
    assert code == 0, stderr
    saved = {path: path.read_bytes() for path in tmp_path.glob("*/.hydra/*.yaml")}
    code, stderr = search(tmp_path, "hydra.sweeper.sampler.seed=1")
    assert code == 2
    assert re.fullmatch(rf"error: sweep directory {tmp_path} holds another sweep \(the same overrides, other sweeper settings: "
                        r"hydra.sweeper.sampler.seed: 0 there, 1 here\): give this sweep its own folder[^\n]*\n", stderr), stderr
    assert {path: path.read_bytes() for path in tmp_path.glob("*/.hydra/*.yaml")} == saved  # every trial's record of itself
