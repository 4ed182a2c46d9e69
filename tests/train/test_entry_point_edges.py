"""Entry points: quick shrinking around disabled stages, settings refused before the run claims its
folder, learned_from runs without team rounds, glob sweeps and their summaries."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from .conftest import CONFIGS, TINY, TRAIN, compose_entry, load_entry_point, main_in_process, run_entry_point


@pytest.fixture(scope="module")
def run_without_team_rounds(tmp_path_factory):
    """A quick learned run with ``learned.team=null`` (no team rounds): ``(run_dir, results)``."""
    run_dir = tmp_path_factory.mktemp("no_team_rounds")
    overrides = ("learned.team=null", "learned.conditioned.enabled=false")
    return run_dir, load_entry_point("desirability").run(compose_entry("desirability", *overrides), run_dir)


def test_quick_leaves_a_disabled_stage_disabled(run_without_team_rounds):
    """quick=true shrinks the stages that run; a stage set to null stays off (it made a partial
    learned.team of quick's keys, refused as missing lr, noise, ...)."""
    run_dir, results = run_without_team_rounds
    assert results["config"]["learned"]["team"] is None
    assert not (run_dir / "learned" / "team_round_1").exists()
    assert all(entry["team_rounds"] == [] for entry in results["subsystems"].values())


def test_learned_from_a_run_without_team_rounds(run_without_team_rounds, tmp_path):
    """learned.team=null is a run with no team rounds: its networks load (an AttributeError before)."""
    run_dir, _ = run_without_team_rounds
    results = load_entry_point("continuous").run(compose_entry("continuous", f"learned_from={run_dir}", "sampled=false"), tmp_path)
    assert "learned_component_1" in results["modes"]


@pytest.mark.parametrize(("override", "key"), [
    ("learned.training.relative_entropy_dt=0.3", "learned.training.relative_entropy_dt"),
    ("learned.training.exploration=[0.3,0.1,0.2]", "learned.training.exploration"),
    ("learned.training.control_limit=[3.0,1.5,1.0]", "learned.training.control_limit"),
    ("learned.training.restart_noise=[1.0,1.0,0.2]", "learned.training.restart_noise"),
])
def test_training_settings_the_trainer_refuses_are_refused_before_the_folder_is_claimed(tmp_path, override, key):
    """A training setting that cannot run is a configuration error naming its key before any work:
    the folder is not claimed, so the corrected command runs into it (they were refused by the
    first trainer, after the reference episodes, with the folder claimed by the refused config)."""
    desirability = load_entry_point("desirability")
    run_dir = tmp_path / "run"
    with pytest.raises(desirability.ConfigError, match=key.replace(".", r"\.")):
        desirability.run(compose_entry("desirability", override), run_dir)
    assert not (run_dir / "run.lock").exists() and not (run_dir / "tensorboard").exists()


def test_a_glob_sweep_runs_and_summarize_names_its_failed_jobs(tmp_path):
    """A glob over a config group (solver=glob(...)) is one of Hydra's sweeps: it ran into a
    traceback ('ConfigLoader is not set') before composing; and as its job list cannot be rebuilt
    from multirun.yaml, summarize took its failed jobs for none and exited 0."""
    sweep_dir = tmp_path / "sweep"
    done = run_entry_point("discrete", "-m", *TINY, "progress=false", "episodes=2", "solver=glob(fixed_point)", "tasks.kappa=100,-1",
                           f"hydra.sweep.dir={sweep_dir}")
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert (sweep_dir / "0" / "results.json").is_file() and (sweep_dir / "1" / "failed.txt").is_file()
    assert "job 1 (" in done.stderr.splitlines()[-1] and "tasks.kappa must be positive" in done.stderr.splitlines()[-1]
    summarize = subprocess.run([sys.executable, str(TRAIN / "summarize.py"), str(sweep_dir)], capture_output=True, text=True,
                               timeout=120)  # fmt: skip
    assert summarize.returncode == 1, summarize.stderr
    assert re.fullmatch(r"warning: 1 of the sweep's jobs did not finish and are not in the table: job 1 \([^)]*tasks.kappa=-1\) "
                        r"failed: tasks.kappa must be positive and finite, got -1.0\n", summarize.stderr), summarize.stderr


def test_summarize_a_folder_of_single_runs_names_no_job(tmp_path):
    """summarize.py takes any folder of runs: two finished single runs are the whole folder (it
    read one run's own overrides as a sweep's job list and said 'job 0 (...) never started', exit 1)."""
    done = run_entry_point("discrete", *TINY, "progress=false", "episodes=2", f"hydra.run.dir={tmp_path / 'a'}")
    assert done.returncode == 0, done.stderr
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    summarize = subprocess.run([sys.executable, str(TRAIN / "summarize.py"), str(tmp_path)], capture_output=True, text=True,
                               timeout=120)  # fmt: skip
    assert summarize.returncode == 0 and summarize.stderr == "", summarize.stderr
    assert [line.split()[0] for line in summarize.stdout.splitlines()[1:3]] == ["a", "b"]


def test_main_job_refuses_a_choice_that_runs_nothing(monkeypatch, capsys):
    """--no-learned with --only naming learned runs alone ran nothing and exited 0."""
    paper = load_entry_point("paper")
    monkeypatch.setattr(paper.subprocess, "run", lambda *args, **kwargs: pytest.fail("an experiment ran"))
    monkeypatch.setattr(sys, "argv", ["paper.py", "--no-learned", "--only", "desirability_new_target"])
    with pytest.raises(SystemExit) as exit_info:
        paper.main()
    assert exit_info.value.code == 2
    assert "--no-learned skips desirability_new_target" in capsys.readouterr().err


@pytest.mark.parametrize(("name", "args", "message"), [
    # The deleted group's node is left with the keys the experiment sets: a plain dict, no GridWorld
    # ('dict' object has no attribute 'n_cells').
    ("discrete", [*TINY, "~world"], "error: world: needs a _target_ node"),
    # quick's controller keys alone, no dt ('<' not supported between 'int' and 'NoneType').
    ("continuous", ["quick=true", "~controller"], "error: controller.dt must be positive and finite, got None"),
    ("continuous", ["quick=true", "controller.dt=null"], "error: controller.dt must be positive and finite, got None"),
    # Hydra's bare ValueError 'Config group override must be a string or a list. Got NoneType'.
    ("discrete", [*TINY, "kernel=null"], "error: kernel: a config group takes the name of one of its configs"),
    # tasks.goals left '???' was read by the memory check ('str' object has no attribute 'get', a traceback).
    ("discrete", ["~tasks"], "error: tasks.goals has no value"),
])
def test_a_deleted_or_null_group_is_one_line(tmp_path, capsys, name, args, message):
    assert main_in_process(name, *args, "progress=false", f"hydra.run.dir={tmp_path}") == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run.lock").exists()


def test_summarize_without_a_column_to_plot_says_so(tmp_path, capsys):
    """--show naming no column: no plot, said so, and an earlier summary.png removed (it printed
    'plot: .../summary.png' with no file written, or an earlier call's plot left beside the table)."""
    for run, gap in (("0", 1.0), ("1", 2.0)):
        (tmp_path / run).mkdir()
        (tmp_path / run / "results.json").write_text(json.dumps({"subsystems": {"1": {"gap": gap}}, "config": {"seed": int(run)}}))
    summarize = load_entry_point("summarize")
    summarize.main([str(tmp_path), "--show", "gap"])
    assert (tmp_path / "summary.png").is_file() and f"plot:  {tmp_path / 'summary.png'}" in capsys.readouterr().out
    summarize.main([str(tmp_path), "--show", "nothing"])
    assert "plot:  none (no column's name has a part among --show nothing)" in capsys.readouterr().out
    assert not (tmp_path / "summary.png").exists()


def test_learned_values_of_another_duration_are_refused_before_the_run(run_without_team_rounds, tmp_path):
    """A learned run of duration 1 (quick) used for the default duration 20: refused naming it (the
    checkpoint's own t_f was taken, and the closed loop failed part way, its folder claimed: 't must
    be in [0, t_f] = [0, 1], got values in [1.2, 1.2]')."""
    run_dir, _ = run_without_team_rounds
    continuous = load_entry_point("continuous")
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("continuous", overrides=["progress=false", f"learned_from={run_dir}", "sampled=false", "seeds=1"])
    with pytest.raises(continuous.ConfigError, match=r"learned_from: .* was trained for duration = 1, this run's is 20"):
        continuous.run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_printed_learned_from_command_runs(run_without_team_rounds, tmp_path, capsys):
    """The command train/desirability.py prints for its learned values runs them (it named
    learned_from alone: after quick=true, or for experiment=final_cost, another problem)."""
    run_dir, results = run_without_team_rounds
    load_entry_point("desirability").report(results, run_dir / "results.json", [], run_dir / "tensorboard", run_dir)
    line = capsys.readouterr().out.splitlines()[-1]
    words = line.split("(use: python train/continuous.py ", 1)[1].rstrip(")").split()
    assert words == ["experiment=new_target", "quick=true", f"learned_from={run_dir}"], line
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("continuous", overrides=["progress=false", "sampled=false", *words])
    assert "learned_component_1" in load_entry_point("continuous").run(cfg, tmp_path, explicit=[w.split("=")[0] for w in words])["modes"]


@pytest.mark.parametrize("name", ["discrete", "continuous"])
def test_the_meta_device_is_one_line(tmp_path, capsys, name):
    """device=meta made tensors with no values: 'Tensor.item() cannot be called on meta tensors'
    part way into the run, its folder claimed."""
    args = [*TINY] if name == "discrete" else ["quick=true"]
    assert main_in_process(name, *args, "device=meta", "progress=false", f"hydra.run.dir={tmp_path}") == 2
    err = capsys.readouterr().err
    assert err.startswith("error: device: 'meta' holds no values") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run.lock").exists()


def test_summarize_names_the_jobs_of_a_sweep_where_none_finished(tmp_path):
    """Every job failed: their errors are the summary (it said only 'no results.json under DIR', exit 2)."""
    sweep_dir = tmp_path / "sweep"
    done = run_entry_point("discrete", "-m", *TINY, "progress=false", "episodes=2", "tasks.kappa=-1,-2", f"hydra.sweep.dir={sweep_dir}")
    assert done.returncode == 1, done.stderr
    summarize = subprocess.run([sys.executable, str(TRAIN / "summarize.py"), str(sweep_dir)], capture_output=True, text=True,
                               timeout=120)  # fmt: skip
    assert summarize.returncode == 1, summarize.stderr
    assert re.fullmatch(rf"error: none of the sweep's jobs finished \(no results.json under {re.escape(str(sweep_dir))}\): "
                        r"job 0 \([^)]*tasks.kappa=-1\) failed: tasks.kappa must be positive and finite, got -1.0; "
                        r"job 1 \([^)]*tasks.kappa=-2\) failed: tasks.kappa must be positive and finite, got -2.0\n",
                        summarize.stderr), summarize.stderr
