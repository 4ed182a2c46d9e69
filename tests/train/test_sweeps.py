"""A sweep with a failing job: the other jobs run, the failure is named, the exit code says so, and
train/summarize.py names the job missing from its table."""

from __future__ import annotations

import contextlib
import csv
import io
import re
import shutil
from pathlib import Path

import pytest

from .conftest import ROOT, TINY, load_entry_point, main_in_process, without_figures

PRECISIONS = ("[1,1]", "[1,-1]", "[1,4]")  # job 1 is refused by the kernel


@pytest.fixture(scope="module")
def failed_sweep(tiny_run, tmp_path_factory):
    """``(sweep folder, exit code, stderr)`` of a 3-job sweep whose job 1 fails."""
    run_dir, _ = tiny_run
    sweep_dir = tmp_path_factory.mktemp("failed_sweep")
    stderr = io.StringIO()
    with pytest.MonkeyPatch.context() as monkeypatch, contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        without_figures(monkeypatch)
        code = main_in_process(
            "discrete", "-m", *TINY, f"compose_from={run_dir}", f"kernel.precision={','.join(PRECISIONS)}", "episodes=2",
            "progress=false", f"hydra.sweep.dir={sweep_dir}",
        )  # fmt: skip
    return sweep_dir, code, stderr.getvalue()


def test_a_failing_job_does_not_stop_the_sweep(failed_sweep):
    sweep_dir, code, stderr = failed_sweep
    assert code == 1, stderr
    assert sorted(p.parent.name for p in sweep_dir.glob("*/results.json")) == ["0", "2"]
    lines = stderr.splitlines()
    job = r"job 1 \([^)]*kernel.precision=\[1,-1\][^)]*\)"
    message = r"kernel: precision must be a positive scalar or a \(row, col\) pair, got \[1.0, -1.0\]"
    assert re.fullmatch(rf"error: {job}: {message}", lines[0]), stderr
    assert re.fullmatch(rf"error: 1 job\(s\) of {sweep_dir} did not finish: {job} failed: {message}", lines[-1]), stderr
    assert re.fullmatch(message + "\n", (sweep_dir / "1" / "failed.txt").read_text())


def test_summarize_names_the_failed_job(failed_sweep, capsys):
    sweep_dir = failed_sweep[0]
    summarize = load_entry_point("summarize")
    with pytest.raises(SystemExit) as exit_info:
        summarize.main([str(sweep_dir)])
    assert exit_info.value.code == 1
    captured = capsys.readouterr()
    assert re.fullmatch(
        r"warning: 1 of the sweep's jobs did not finish and are not in the table: job 1 \([^)]*kernel.precision=\[1,-1\][^)]*\) "
        r"failed: kernel: precision must be[^\n]*\n",
        captured.err,
    ), captured.err
    with open(sweep_dir / "summary.csv") as f:
        assert [(row["run"], row["kernel.precision"]) for row in csv.DictReader(f)] == [("0", "[1,1]"), ("2", "[1,4]")]
    summarize.main([str(sweep_dir), "--allow-unfinished"])  # the same table, and exit code 0


def test_another_sweep_into_the_same_folder_is_refused(failed_sweep, capsys):
    sweep_dir = failed_sweep[0]
    before = (sweep_dir / "multirun.yaml").read_text()
    assert main_in_process("discrete", "-m", *TINY, "kernel.precision=[1,1],[2,2]", f"hydra.sweep.dir={sweep_dir}") == 2
    stderr = capsys.readouterr().err
    assert re.fullmatch(rf"error: sweep directory {sweep_dir} holds another sweep \(\S*discrete.py [^\n]*\): give this sweep its own folder[^\n]*\n", stderr), stderr
    assert (sweep_dir / "multirun.yaml").read_text() == before


def test_the_same_sweep_runs_again_but_not_after_its_configuration_changed(tmp_path, monkeypatch, capsys):
    """After a config file is edited, the same command line gives other jobs: refused before Hydra
    writes into any job's folder (a job would refuse its folder only after that)."""
    experiments = tmp_path / "configs" / "experiment"
    experiments.mkdir(parents=True)
    tiny = Path(shutil.copy(ROOT / "tests" / "train" / "configs" / "experiment" / "tiny.yaml", experiments))
    sweep_dir = tmp_path / "sweep"
    sweep = ["-m", f"hydra.searchpath=[file://{tmp_path / 'configs'}]", "experiment=tiny", "kernel.precision=[1,1],[1,4]",
             "episodes=2", "progress=false", f"hydra.sweep.dir={sweep_dir}"]  # fmt: skip
    without_figures(monkeypatch)
    assert main_in_process("discrete", *sweep) == 0
    assert main_in_process("discrete", *sweep) == 0  # each job takes its own folder back
    saved = {path: path.read_bytes() for path in sweep_dir.glob("*/.hydra/*.yaml")}
    capsys.readouterr()
    tiny.write_text(tiny.read_text().replace("kappa: 100.0", "kappa: 90.0"))
    assert main_in_process("discrete", *sweep) == 2
    stderr = capsys.readouterr().err
    assert re.fullmatch(rf"error: sweep directory {sweep_dir} holds another sweep \(the same overrides, another configuration "
                        r"\(a config file changed since\?\): tasks.kappa: 100.0 there, 90.0 here\): [^\n]*\n", stderr), stderr
    assert {path: path.read_bytes() for path in sweep_dir.glob("*/.hydra/*.yaml")} == saved
