"""Sweeps through Hydra's other launchers give the basic launcher's results, job by job: joblib's
local processes, submitit's local executor (each job a new process, as on Slurm) and a Ray
cluster on this machine; the Slurm config composes and names what it needs. train/summarize.py
reads those sweeps alike."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import secrets
import shutil
import socket
import subprocess
import sys

import pytest

from .conftest import ROOT, main_in_process, run_entry_point, without_figures
from .launchers import SWEEP, assert_same_sweep, job_results


@pytest.fixture(scope="module")
def basic_sweep(tmp_path_factory):
    """The 4-job sweep through Hydra's basic launcher, in this process."""
    sweep_dir = tmp_path_factory.mktemp("basic_sweep")
    with pytest.MonkeyPatch.context() as monkeypatch, contextlib.redirect_stdout(io.StringIO()):
        without_figures(monkeypatch)
        monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))  # run_hydra extends it: undo after
        assert main_in_process("discrete", "-m", *SWEEP, f"hydra.sweep.dir={sweep_dir}") == 0
    return sweep_dir


def summarized(sweep_dir) -> str:
    done = run_entry_point("summarize", str(sweep_dir))
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.skipif(importlib.util.find_spec("submitit") is None, reason="needs the submitit launcher (the dev extra)")
def test_submitit_local_sweep_equals_the_basic_sweep(basic_sweep, tmp_path):
    sweep_dir = tmp_path / "submitit"
    done = run_entry_point("discrete", "-m", "hydra/launcher=submitit_local", *SWEEP, f"hydra.sweep.dir={sweep_dir}", timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (sweep_dir / ".submitit").is_dir()  # the jobs really went through submitit
    assert_same_sweep(basic_sweep, sweep_dir)
    assert summarized(sweep_dir).count("\n") == summarized(basic_sweep).count("\n")


def test_joblib_sweep_equals_the_basic_sweep(basic_sweep, tmp_path):
    sweep_dir = tmp_path / "joblib"
    done = run_entry_point("discrete", "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *SWEEP, f"hydra.sweep.dir={sweep_dir}",
                           timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert_same_sweep(basic_sweep, sweep_dir)
    assert summarized(sweep_dir).count("\n") == summarized(basic_sweep).count("\n")


def test_slurm_config_composes_and_needs_a_partition():
    if importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        pytest.skip("needs the submitit launcher (the dev extra)")
    shown = run_entry_point("discrete", "hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.gpus_per_node=1",
                            "--cfg", "hydra", "--package", "hydra.launcher")  # fmt: skip
    assert shown.returncode == 0, shown.stderr
    assert "partition: gpu" in shown.stdout and "gpus_per_node: 1" in shown.stdout and "SlurmLauncher" in shown.stdout
    missing = run_entry_point("discrete", "-m", "hydra/launcher=slurm", "kernel.precision=1,2")
    assert missing.returncode == 2, missing.stderr
    assert missing.stderr.startswith("error: ") and "partition" in missing.stderr and missing.stderr.count("\n") == 1, missing.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_head():
    """A Ray head on 127.0.0.1 with a fresh auth token: ``(environment for its clients)``; stopped after, pass or fail."""
    ray = shutil.which("ray", path=os.path.dirname(sys.executable))
    if importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None or ray is None:
        pytest.skip("needs Ray and its launcher (the cluster extra: see README)")
    # Ray resolves 127.0.0.1 to the machine's routable address unless it runs as a one-machine
    # cluster; a token keeps anyone else off it.
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    env.pop("PYTHONPATH", None)  # the jobs must get it from the launcher config's runtime_env
    port = _free_port()
    start = [ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    try:
        started = subprocess.run(start, env=env, capture_output=True, text=True, timeout=120)
        assert started.returncode == 0, started.stderr[-3000:]
        yield {**env, "RAY_ADDRESS": f"127.0.0.1:{port}"}
    finally:
        subprocess.run([ray, "stop", "--force"], env=env, capture_output=True, timeout=120)


@pytest.mark.cluster
def test_ray_cluster_sweep_equals_the_basic_sweep(basic_sweep, ray_head, tmp_path):
    sweep_dir = tmp_path / "ray"
    command = [sys.executable, str(ROOT / "train" / "discrete.py"), "-m", "hydra/launcher=ray_cluster", *SWEEP, f"hydra.sweep.dir={sweep_dir}"]
    done = subprocess.run(command, cwd=ROOT, env=ray_head, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Connected to Ray cluster" in done.stderr or "Connecting to existing Ray cluster" in done.stderr, done.stderr[-2000:]
    assert_same_sweep(basic_sweep, sweep_dir)
    assert len(job_results(sweep_dir)) == 4
    assert summarized(sweep_dir).count("\n") == summarized(basic_sweep).count("\n")
