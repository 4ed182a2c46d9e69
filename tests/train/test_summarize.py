"""A sweep run from the shell (a quoted dict override, composing from saved components) and
train/summarize.py over it."""

from __future__ import annotations

import csv
import json
import re
import shutil

import pytest

from .conftest import load_entry_point
from .test_discrete import POLICIES, check_results, run_cli


@pytest.fixture(scope="module")
def sweep(default_run, tmp_path_factory):
    run_dir, _ = default_run
    sweep_dir = tmp_path_factory.mktemp("sweep")
    done = run_cli(
        "-m", f"compose_from={run_dir}", "'tasks.new={1:[3,3],2:[2,3],3:[5,5]}'", "kernel.precision=[1,1],[1,4]",
        "episodes=5", "progress=false", f"hydra.sweep.dir={sweep_dir}", shell=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("without solving") == 2
    return sweep_dir


def test_sweep_from_the_shell_composes_every_run(sweep):
    runs = sorted(p.parent.name for p in sweep.glob("*/results.json"))
    assert runs == ["0", "1"]
    for name, precision in (("0", [1, 1]), ("1", [1, 4])):
        results = json.loads((sweep / name / "results.json").read_text())
        check_results(results, POLICIES[:-1], 5)
        assert results["config"]["kernel"]["precision"] == precision
        assert results["config"]["tasks"]["new"] == {"1": [3, 3], "2": [2, 3], "3": [5, 5]}
    # A scalar-like (1, 1) precision leaves subsystem 3's weights at (1/2, 1/2); (1, 4) moves subsystem 1's.
    first, second = (json.loads((sweep / n / "results.json").read_text())["subsystems"]["1"]["weights"] for n in ("0", "1"))
    assert first != pytest.approx(second)


def test_summarize_writes_a_table_and_a_plot(sweep, capsys):
    load_entry_point("summarize").main([str(sweep)])
    printed = capsys.readouterr().out
    assert "kernel.precision" in printed and "subsystems.2.gap" in printed and "[1,4]" in printed
    with open(sweep / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [row["run"] for row in rows] == ["0", "1"]
    assert [row["kernel.precision"] for row in rows] == ["[1,1]", "[1,4]"]
    for row in rows:
        results = json.loads((sweep / row["run"] / "results.json").read_text())
        assert float(row["subsystems.1.weights.0"]) == results["subsystems"]["1"]["weights"][0]
        assert float(row["episodes.kernel_composite.success_rate"]) == results["episodes"]["kernel_composite"]["success_rate"]
    assert (sweep / "summary.png").stat().st_size > 0


def test_summarize_without_runs_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_entry_point("summarize").main([str(tmp_path)])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == f"error: no results.json under {tmp_path}\n"


@pytest.fixture
def sweep_copy(sweep, tmp_path):
    copy = tmp_path / "sweep"
    shutil.copytree(sweep, copy)
    return copy


def test_summarize_takes_swept_values_from_each_runs_own_results(sweep_copy, capsys):
    # A folder whose overrides file says another value than the run that wrote its results.json.
    (sweep_copy / "1" / ".hydra" / "overrides.yaml").write_text("- kernel.precision=[9,9]\n")
    load_entry_point("summarize").main([str(sweep_copy)])
    capsys.readouterr()
    with open(sweep_copy / "summary.csv") as f:
        assert [row["kernel.precision"] for row in csv.DictReader(f)] == ["[1,1]", "[1,4]"]


def test_summarize_names_the_jobs_of_a_half_finished_sweep(sweep_copy, capsys):
    (sweep_copy / "1" / "results.json").unlink()  # job 1 killed before it finished
    with pytest.raises(SystemExit) as exit_info:
        load_entry_point("summarize").main([str(sweep_copy)])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert re.fullmatch(
        r"warning: 1 of the sweep's jobs did not finish and are not in the table: job 1 \([^)]*kernel.precision=\[1,4\][^)]*\) "
        r"has no results.json \(killed, or still running\)\n",
        err,
    ), err
    with open(sweep_copy / "summary.csv") as f:
        assert [row["run"] for row in csv.DictReader(f)] == ["0"]


def test_a_truncated_results_json_is_one_line(sweep_copy, capsys):
    path = sweep_copy / "0" / "results.json"
    path.write_text(path.read_text()[:100])
    with pytest.raises(SystemExit) as exit_info:
        load_entry_point("summarize").main([str(sweep_copy)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"error: {path} is not valid JSON \([^\n]*\): it is truncated or damaged; run that job again or remove it\n", err), err
