"""train/continuous.py: every experiment composed with Hydra's compose API, shrunk and run; errors."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torch_lsoc.studies import NoiseStreams, open_loop_reference

from .conftest import CONFIGS, ROOT, load_entry_point, main_in_process

EXPERIMENTS = {"new_target": 2, "final_cost": 3}  # experiment -> number of component tasks
KERNELS = ("identity", "balanced")
MODE_KEYS = {
    "task", "kernel", "success_rate", "terminal_error", "terminal_error_max", "total_cost", "mean_ess",
    "rollouts_per_s", "time_s", "seeds",
}  # fmt: skip
SEEDS = 2  # quick=true sets it


@pytest.fixture(scope="module")
def continuous():
    return load_entry_point("continuous")


def compose_continuous(*overrides: str):
    load_entry_point("continuous")  # registers its config schema
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("continuous", overrides=["progress=false", "quick=true", *overrides])


def mode_names(n_tasks: int) -> list[str]:
    names = [f"component_{f + 1}" for f in range(n_tasks)]
    for kernel in KERNELS:
        names.append(f"online_composite_{kernel}")
        for weights in ("", "_kernel_weights"):
            names += [f"offline_composite_{kernel}{weights}", f"offline_composite_{kernel}{weights}_recorded_disturbance"]
    return names + [f"replay_component_{f + 1}" for f in range(n_tasks)]


def test_default_is_example_2():
    cfg = compose_continuous()
    assert cfg.name == "new_target" and cfg.tasks.new == [35.0, 20.0] and cfg.seeds >= 20


def test_default_controller_is_the_papers_finite_horizon_at_its_noise_level(continuous):
    cfg = compose_continuous("quick=false")
    exp = continuous.build(cfg)
    controllers = exp.build_controllers()
    for controller in controllers.values():  # every window runs to t_f: all steps left, from the first
        assert [controller.window(n * exp.dt) for n in (0, 1, exp.n_steps - 1)] == [exp.n_steps, exp.n_steps - 1, 1]
    assert list(cfg.controller.noise_sigma) == list(cfg.disturbance) == [0.05, 0.025]


@pytest.mark.parametrize("experiment", sorted(EXPERIMENTS))
def test_experiment_runs_tiny_and_writes_everything(continuous, experiment, tmp_path):
    n_tasks = EXPERIMENTS[experiment]
    results = continuous.run(compose_continuous(f"experiment={experiment}"), tmp_path)
    assert set(results) == {"modes", "weights", "open_loop_reference", "timings", "config"}
    assert sorted(results["open_loop_reference"]) == sorted([f"component_{f + 1}" for f in range(n_tasks)] + ["new"])
    assert list(results["modes"]) == mode_names(n_tasks)
    for name, mode in results["modes"].items():
        replayed = name.startswith(("offline", "replay"))
        extra = {"disturbance", "mixing", "offline_weights"} if name.startswith("offline") else {"disturbance"} if replayed else set()
        assert set(mode) == MODE_KEYS | extra
        assert mode["seeds"] == SEEDS and 0 <= mode["success_rate"] <= 1
        assert sorted(mode["terminal_error"]) == ["1", "2", "3"]
        assert all(math.isfinite(v) and v >= 0 for v in mode["terminal_error"].values())
        assert math.isfinite(mode["total_cost"]) and mode["time_s"] > 0
        if replayed:  # replays recordings: no rollouts, no ESS
            assert mode["mean_ess"] is None and mode["rollouts_per_s"] is None
            assert mode["disturbance"] == ("recorded" if name.endswith("recorded_disturbance") else "fresh")
        if name.startswith("offline"):
            assert sorted(mode["mixing"]) == ["1", "2", "3"]
            for mix in mode["mixing"].values():
                assert math.isclose(sum(mix["mean_weights"]), 1.0, rel_tol=1e-9) and mix["dominant_switches_per_episode"] >= 0
            kernel_only = "_kernel_weights" in name
            assert mode["offline_weights"] == ("kernel" if kernel_only else "recorded_log_z")
            if kernel_only:  # constant in time: exactly the kernel weights w̃, never a switch
                for j, mix in mode["mixing"].items():
                    assert mix["mean_weights"] == pytest.approx(results["weights"][mode["kernel"]][j], rel=1e-12)
                    assert mix["dominant_switches_per_episode"] == 0
        if not replayed:
            assert 1 <= mode["mean_ess"] <= results["config"]["controller"]["n_rollouts"]
            assert mode["rollouts_per_s"] > 0
    for kernel in KERNELS:  # the kernel-weight replay is a different flight from the recorded-weight one
        recorded, constant = (results["modes"][f"offline_composite_{kernel}{s}"]["terminal_error"] for s in ("", "_kernel_weights"))
        assert recorded != constant
    for kernel in KERNELS:
        weights = results["weights"][kernel]
        assert sorted(weights) == ["1", "2", "3"]
        assert all(len(w) == n_tasks and math.isclose(sum(w), 1.0, rel_tol=1e-9) for w in weights.values())
    if experiment == "new_target":  # docs/continuous_experiment.md: P = I makes subsystem 2's composite component 2
        assert results["weights"]["identity"]["2"][1] > 1 - 1e-12
        assert 0.3 < results["weights"]["balanced"]["2"][0] < 0.7
    else:  # one target for every component: any kernel gives equal weights
        assert all(w == pytest.approx([1 / 3] * 3) for k in KERNELS for w in results["weights"][k].values())

    assert (tmp_path / "results.json").exists() and not list(tmp_path.rglob(".tmp-*"))
    assert {p.name for p in (tmp_path / "figures").glob("*.png")} == {f"{m}.png" for m in mode_names(n_tasks)} | {"success_rates.png"}
    assert len(list((tmp_path / "recordings").glob("*.pt"))) == n_tasks * SEEDS
    (event_file,) = tmp_path.glob(f"tensorboard/{experiment}__seed0/events.out.tfevents.*")
    events = EventAccumulator(str(event_file), size_guidance={"scalars": 0}).Reload()
    tags = events.Tags()
    for tag in (
        "perf/component_1/success_rate",
        "perf/offline_composite_balanced/success_rate",
        "perf/offline_composite_balanced_kernel_weights_recorded_disturbance/success_rate",
        "perf/replay_component_1/success_rate",
        "open_loop/new/straight_line_success",
        "weights/balanced/subsystem_2/component_1",
        "error/online_composite_identity/agent_3",
    ):
        assert tag in tags["scalars"]
    assert "trajectories/offline_composite_balanced" in tags["images"] and "summary/success_rates" in tags["images"]
    assert "_hparams_/session_start_info" in events.PluginTagToContent("hparams")


def test_open_loop_reference_is_exact_without_disturbance_and_bounded_by_along_track_drift(continuous):
    cfg = compose_continuous("quick=false", "disturbance=[0.0,0.0]")
    exp = continuous.build(cfg)
    targets = exp.new_target.expand(3, 2)
    calm = open_loop_reference(exp, targets, cfg.radius, 10, NoiseStreams(0)).as_dict()
    assert calm["straight_line_success"] == 1.0 and calm["along_track_sd"] == 0.0 and calm["along_track_bound"] == 1.0
    exp = continuous.build(compose_continuous("quick=false"))  # the paper's disturbance (0.05, 0.025), t_f = 20 s
    ref = open_loop_reference(exp, targets, cfg.radius, 4000, NoiseStreams(0)).as_dict()
    assert ref["along_track_sd"] == pytest.approx(0.05 * 20**1.5 / math.sqrt(3), rel=1e-12)  # 2.58 m
    # Monte Carlo success (s.e. <= 0.008 at 4000 episodes) cannot beat the along-track bound by 4 s.e.
    assert ref["straight_line_success"] <= ref["along_track_bound"] + 0.032


def test_duration_must_be_a_multiple_of_dt(continuous, tmp_path):
    with pytest.raises(continuous.ConfigError, match="duration must be a positive multiple of controller.dt"):
        continuous.run(compose_continuous("controller.dt=0.3"), tmp_path)  # quick: duration 1.0
    assert not list(tmp_path.iterdir())  # refused before anything is written


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["kernels.balanced.precision=-1"], "error: kernels.balanced: precision must be finite and positive"),
    ],
)
def test_bad_config_is_one_line_on_the_command_line(tmp_path, args, message):
    done = subprocess.run(
        [sys.executable, str(ROOT / "train" / "continuous.py"), "quick=true", *args, f"hydra.run.dir={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.startswith(message), done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "results.json").exists()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["quick=false", "controller.horizon=0"], "controller.horizon must be a positive integer, got 0"),
        (["quick=false", "controller.n_rollouts=0"], "controller.n_rollouts must be a positive integer, got 0"),
        (["disturbance=[-0.05,0.025]"], r"disturbance must be the plant's noise on each of the 2 control channels, finite and >= 0 .*got \[-0.05, 0.025\]"),
        (["disturbance=[0.05]"], r"disturbance must be the plant's noise on each of the 2 control channels.*got \[0.05\]"),
        (["tasks.new=[nan,20]"], r"tasks.new must be finite, got \[nan, 20.0\]"),
        (["tasks.components=[[35.0,28.0],[inf,14.0]]"], r"tasks.components must be finite"),
        (["tasks.starts=[[0.0,0.0,1.0,0.0],[1.0,1.0,1.0,0.0]]"], r"tasks.starts must be one finite \(x, y, v, φ\) per agent: \(3, 4\), got \(2, 4\)"),
        (["tasks.goal=[35.0,20.0,1.0]"], r"tasks.goal must be one point \(x, y\): shape \(2,\), got \(3,\)"),
        (["tasks.new=[35.0,20.0,1.0]"], r"tasks.new must be one point \(x, y\): shape \(2,\), got \(3,\)"),
        (["tasks.starts=[[0.0,0.0,1.0],[1.0,1.0,1.0,0.0],[2.0,2.0,1.0,0.0]]"], r"tasks.starts: expected sequence of length 3"),
        (["cost.pairs=[[1,4]]"], r"cost.pairs must be \[j, k\] of two agents of the graph"),
        (["quick=false", "duration=inf"], "duration must be positive and finite, got inf"),
        (["radius=inf"], "radius must be positive and finite, got inf"),
        (["controller.dt=inf"], "controller.dt must be positive and finite, got inf"),
        (["seed=-1"], r"seed must be an integer in \[0, 2\*\*63\), got -1"),
        # Below 2**63 itself, but episode 1's fresh-disturbance stream (seed 1 + 100003 seed + 1) is not.
        (["seed=1000000000000000"], r"seed: seed=1000000000000000 gives the fresh_episode stream \(index 1\) the seed 100003000000000000002"),
    ],
)
def test_configuration_errors_are_raised_before_anything_runs(continuous, tmp_path, overrides, message):
    with pytest.raises(continuous.ConfigError, match=message):
        continuous.run(compose_continuous(*overrides), tmp_path)
    assert not list(tmp_path.iterdir())


def test_whole_numbers_in_nested_coordinate_lists_are_read_as_floats(continuous):
    """tasks.components and tasks.starts take [[30,20],...] as tasks.new takes [35,20]."""
    exp = continuous.build(compose_continuous("tasks.components=[[30,20],[40,20]]", "tasks.starts=[[0,0,1,0],[1,0,1,0],[2,0,1,0]]"))
    assert exp.component_targets.dtype == exp.starts.dtype == torch.float64
    assert exp.component_targets.tolist() == [[30.0, 20.0], [40.0, 20.0]] and exp.starts[:, 0].tolist() == [0.0, 1.0, 2.0]


def test_quick_refuses_to_replace_explicit_keys_on_the_command_line(tmp_path, capsys):
    # quick=true sets seeds and controller.horizon itself: given as well, they would be lost.
    assert main_in_process("continuous", "quick=true", "seeds=5", "controller.horizon=7", f"hydra.run.dir={tmp_path}") == 2
    assert capsys.readouterr().err == (
        "error: quick: quick=true sets seeds=2, controller.horizon=3, and you also gave seeds=5, controller.horizon=7: "
        "drop quick=true or those overrides\n"
    )
    assert not (tmp_path / "run.lock").exists() and not (tmp_path / "results.json").exists()  # refused before it ran


def test_quick_refuses_to_replace_explicit_keys(continuous, tmp_path):
    cfg = compose_continuous("controller.horizon=5")
    with pytest.raises(continuous.ConfigError, match=r"quick=true sets controller.horizon=3, and you also gave controller.horizon=5"):
        continuous.run(cfg, tmp_path, explicit=["controller.horizon"])
    assert not list(tmp_path.iterdir())
