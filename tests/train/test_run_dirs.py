"""Run folders: unique per run, claimed by one run, cleaned of a killed attempt's leftovers; SIGTERM
and a full disk leave no temporary file and say what happened in one line."""

from __future__ import annotations

import errno
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from common.rundir import RunDirectoryError, check_run_dir, claimed, identity
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from .conftest import CONFIGS, ROOT, TINY, TRAIN, main_in_process, run_entry_point, without_figures

# A torch.save killed by SIGTERM after writing part of a real file; in-memory saves (the save-time
# check that metadata loads back) are left alone.
KILL_MID_WRITE = """
import io, os, signal, torch
_save = torch.save
def killed(obj, f, *args, **kwargs):
    if isinstance(f, io.BytesIO):
        return _save(obj, f, *args, **kwargs)
    f.write(b"half a file")
    os.kill(os.getpid(), signal.SIGTERM)
torch.save = killed
"""


def leftovers(run_dir) -> list[str]:
    return sorted(str(p.relative_to(run_dir)) for p in run_dir.rglob("*.tmp"))


def test_default_run_and_sweep_folders_are_unique_per_process(discrete):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("discrete", return_hydra_config=True)
    for key in ("hydra.run.dir", "hydra.sweep.dir"):
        folder = str(cfg.hydra.run.dir if key == "hydra.run.dir" else cfg.hydra.sweep.dir)
        # Sub-second time and the process id: two launches in one second get two folders.
        assert re.search(rf"/\d{{4}}-\d\d-\d\d_\d\d-\d\d-\d\d\.\d{{6}}_{os.getpid()}$", folder), folder


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny run of the entry point: its folder."""
    run_dir = tmp_path_factory.mktemp("finished")
    with pytest.MonkeyPatch.context() as monkeypatch:
        without_figures(monkeypatch)
        assert main_in_process("discrete", *TINY, "progress=false", f"hydra.run.dir={run_dir}") == 0
    return run_dir


def test_another_runs_folder_is_refused_before_hydra_writes_into_it(finished, capsys):
    overrides, results = (finished / ".hydra" / "overrides.yaml").read_text(), (finished / "results.json").read_bytes()
    assert main_in_process("discrete", *TINY, "progress=false", "lam=0.5", f"hydra.run.dir={finished}") == 2
    assert re.fullmatch(
        rf"error: run directory {finished} holds the results of another run \(its configuration differs \(lam: 1.0 there, "
        r"0.5 here\)\): give this run its own folder[^\n]*\n",
        stderr := capsys.readouterr().err,
    ), stderr
    # The first run's record of itself is untouched.
    assert (finished / ".hydra" / "overrides.yaml").read_text() == overrides
    assert (finished / "results.json").read_bytes() == results


def test_a_killed_rerun_leaves_no_results_and_the_next_one_finishes(finished, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    # An earlier attempt's half-written files, as an atomic writer leaves them when killed by SIGKILL.
    (run_dir / ".results.json.abc123.tmp").write_text("{")
    (run_dir / "components" / ".tasks_subsystem_1.pt.def456.tmp").write_bytes(b"half")
    argv = [sys.executable, str(TRAIN / "discrete.py"), *TINY, "progress=false", f"hydra.run.dir={run_dir}"]
    rerun = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until the re-run has claimed the folder and cleared it
        try:
            owner = json.loads((run_dir / "run.lock").read_text())
        except ValueError:
            owner = {}
        if owner.get("pid") == rerun.pid and not (run_dir / "results.json").exists() and not leftovers(run_dir):
            break
        time.sleep(0.05)
    else:
        rerun.kill()
        pytest.fail("the re-run never claimed its folder")
    rerun.send_signal(signal.SIGTERM)
    assert rerun.wait(timeout=60) == 128 + signal.SIGTERM, rerun.stderr.read()
    assert not (run_dir / "results.json").exists()  # the old numbers do not sit beside new components
    assert leftovers(run_dir) == []
    without_figures(monkeypatch)
    assert main_in_process("discrete", *TINY, "progress=false", f"hydra.run.dir={run_dir}") == 0
    assert json.loads((run_dir / "results.json").read_text())["converged"] is True


def test_a_rerun_replaces_the_earlier_attempts_tensorboard_run(finished, tmp_path, monkeypatch):
    """Everything is logged again: one tensorboard run, with each step once, not one per attempt."""
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    without_figures(monkeypatch)
    assert main_in_process("discrete", *TINY, "progress=false", f"hydra.run.dir={run_dir}") == 0
    (board,) = (run_dir / "tensorboard").iterdir()
    assert board.name == "tiny__seed0" and len(list(board.glob("events.out.tfevents.*"))) == 1
    events = EventAccumulator(str(board))
    events.Reload()
    assert [e.step for e in events.Scalars("gap/subsystem_1")] == [0]


def test_sigterm_mid_write_removes_the_temporary_file(tmp_path):
    done = run_entry_point("discrete", *TINY, "progress=false", f"hydra.run.dir={tmp_path}", prelude=KILL_MID_WRITE)
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert "Traceback" not in done.stderr
    assert leftovers(tmp_path) == [] and not (tmp_path / "results.json").exists()


def test_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    real_save = torch.save

    def disk_full(obj, f, *args, **kwargs):
        if isinstance(f, io.BytesIO):
            return real_save(obj, f, *args, **kwargs)
        f.write(b"half a file")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() raises it: no file name

    monkeypatch.setattr(torch, "save", disk_full)
    assert main_in_process("discrete", *TINY, "progress=false", f"hydra.run.dir={tmp_path}") == 1
    assert re.fullmatch(
        rf"error: the disk is full \(No space left on device writing {tmp_path}/components/tasks_subsystem_1\.pt\): "
        r"free space[^\n]*\n",
        stderr := capsys.readouterr().err,
    ), stderr
    assert leftovers(tmp_path) == []


def test_a_claimed_folder_is_refused_while_its_run_is_going(tmp_path):
    ours = identity("discrete", {"lam": 1.0})
    with claimed(tmp_path, ours):
        with pytest.raises(RunDirectoryError, match=rf"is in use by a run still going \(pid {os.getpid()} on "):
            with claimed(tmp_path, ours):
                pass
    with claimed(tmp_path, ours):  # released when its run ended: the same run may come back
        pass
    with pytest.raises(RunDirectoryError, match=r"holds the results of another run \(its configuration differs \(lam: 1.0 there, 2.0 here\)\)"):
        check_run_dir(tmp_path, identity("discrete", {"lam": 2.0}))
    with pytest.raises(RunDirectoryError, match=r"holds the results of another run \(it is a run of train/discrete.py\)"):
        check_run_dir(tmp_path, identity("continuous", {"lam": 1.0}))


def test_results_of_a_run_that_recorded_no_configuration_are_refused(tmp_path):
    (tmp_path / "results.json").write_text("{}")
    (tmp_path / "components").mkdir()
    with pytest.raises(RunDirectoryError, match="already holds components, results.json of a run that did not record its configuration"):
        check_run_dir(tmp_path, identity("discrete", {}))
