"""train/desirability.py and the learned modes of train/continuous.py, shrunk (quick=true) and run; errors."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from .conftest import CONFIGS, compose_entry, load_entry_point, main_in_process

LEARNED_MODES = ["learned_component_1", "learned_component_2", "learned_composite_identity", "learned_blend_identity",
                 "learned_composite_balanced", "learned_blend_balanced", "learned_conditioned"]


@pytest.fixture(scope="module")
def learned_run(tmp_path_factory):
    """A quick learned run of Example 2: ``(run_dir, results)``."""
    run_dir = tmp_path_factory.mktemp("learned")
    return run_dir, load_entry_point("desirability").run(compose_entry("desirability"), run_dir)


def test_learned_run_writes_checkpoints_results_figures_and_tensorboard(learned_run):
    run_dir, results = learned_run
    tags = [f"subsystem_{j}" for j in (1, 2, 3)] + [f"conditioned_subsystem_{j}" for j in (1, 2, 3)]
    assert list(results["subsystems"]) == tags and results["conditioned"] is True
    for tag, entry in results["subsystems"].items():
        assert (run_dir / "learned" / f"{tag}.pt").is_file() and entry["checkpoint"].endswith(f"{tag}.pt")
        assert entry["steps"] == 12 and entry["relative_entropy_steps"] == 4 and math.isfinite(entry["final_relative_entropy"])
        assert entry["train_s"] > 0 and len(entry["final_loss_per_task"]) == (1 if "conditioned" in tag else 2)
        if not tag.startswith("conditioned"):  # validated against the reference path-integral runs, one number per task
            assert len(entry["V_rel_rms"]) == len(entry["control_rel_l2"]) == 2
        # One round on the team's own closed loop (quick: 4 + 4 steps); its networks are the run's.
        assert [(r["steps"], r["relative_entropy_steps"]) for r in entry["team_rounds"]] == [(8, 4)]
        assert (run_dir / "learned" / "team_round_1" / f"{tag}.pt").is_file()
        # The last stage, on the team's closed-loop cost, writes the final networks.
        assert (run_dir / "learned" / "team_closed_loop" / f"{tag}.pt").is_file() and "team_closed_loop" in entry["checkpoint"]
    # Team success before the round and after it: per component task, or per drawn target.
    assert [len(r) for r in results["team"]["components"]["success"]] == [2, 2]
    assert [len(r) for r in results["team"]["conditioned"]["success"]] == [2, 2]
    assert json.loads((run_dir / "results.json").read_text())["subsystems"].keys() == results["subsystems"].keys()
    figures = sorted(p.name for p in (run_dir / "figures").glob("*.png"))
    assert figures == ["losses.png", "team_closed_loop.png", "team_success.png", "value_subsystem_1.png", "value_subsystem_2.png",
                       "value_subsystem_3.png"]
    assert list((run_dir / "tensorboard").rglob("events.out.tfevents.*"))


def test_learned_modes_run_from_the_checkpoints_alone(learned_run, tmp_path):
    """sampled=false: the learned modes only, nothing trained and no rollout sampled."""
    run_dir, _ = learned_run
    results = load_entry_point("continuous").run(compose_entry("continuous", f"learned_from={run_dir}", "sampled=false"), tmp_path)
    assert list(results["modes"]) == LEARNED_MODES
    for mode in results["modes"].values():
        assert mode["disturbance"] == "fresh" and mode["mean_ess"] is None and mode["rollouts_per_s"] is None
        assert 0 <= mode["success_rate"] <= 1 and mode["seeds"] == 2
    grid = results["learned_conditioned_grid"]
    assert len(grid["success_rate"]) == len(grid["y"]) and all(len(row) == len(grid["x"]) for row in grid["success_rate"])
    assert (tmp_path / "figures" / "learned_conditioned_grid.png").is_file()


def test_learned_modes_of_a_float64_run_run_in_float32(learned_run, tmp_path):
    """learned_from= loads the networks cast to the configured dtype."""
    run_dir, _ = learned_run
    continuous = load_entry_point("continuous")
    cfg = compose_entry("continuous", f"learned_from={run_dir}", "sampled=false", "dtype=float32")
    results = continuous.run(cfg, tmp_path)
    assert list(results["modes"]) == LEARNED_MODES and results["config"]["dtype"] == "float32"
    assert all(0 <= mode["success_rate"] <= 1 for mode in results["modes"].values())


def test_a_sweep_of_the_learned_modes_reads_the_checkpoints_only(learned_run, tmp_path):
    """``-m`` through main(): Hydra's flags first on the command line, then the overrides."""
    run_dir, _ = learned_run
    code = main_in_process("continuous", "-m", "quick=true", "progress=false", f"learned_from={run_dir}", "sampled=false",
                           "kernels.balanced.precision=0.001,0.02", f"hydra.sweep.dir={tmp_path}")
    assert code == 0
    jobs = [json.loads((tmp_path / str(n) / "results.json").read_text()) for n in (0, 1)]
    assert [job["config"]["kernels"]["balanced"]["precision"] for job in jobs] == [0.001, 0.02]
    assert all(list(job["modes"]) == LEARNED_MODES for job in jobs)
    assert jobs[0]["weights"]["balanced"] != jobs[1]["weights"]["balanced"]


def test_a_run_started_again_in_its_folder_resumes_every_stage_from_its_checkpoints(learned_run, tmp_path, monkeypatch):
    """The same configuration in the same folder (a re-run after a kill) trains nothing again:
    every stage's checkpoint is complete, so the numbers and the team runs come out the same."""
    from torch_lsoc.continuous.learned import ValueTrainer

    run_dir, first = learned_run
    again = tmp_path / "again"
    shutil.copytree(run_dir, again)

    def no_step(*_):
        raise AssertionError("a finished stage was trained again")

    monkeypatch.setattr(ValueTrainer, "loss", no_step)
    results = load_entry_point("desirability").run(compose_entry("desirability"), again)
    for tag, entry in first["subsystems"].items():
        assert results["subsystems"][tag]["final_loss"] == entry["final_loss"]
    assert results["team"]["components"]["success"] == first["team"]["components"]["success"]


def test_a_run_started_again_continues_its_tensorboard_run(learned_run, tmp_path):
    """One tensorboard run per run folder: the stages done before are in it once, and the attempt
    that resumes them logs into it (not into a run of its own beside it)."""
    run_dir, first = learned_run
    again = tmp_path / "again"
    shutil.copytree(run_dir, again)
    (again / "results.json").unlink()  # as a kill before the end leaves it
    load_entry_point("desirability").run(compose_entry("desirability"), again)
    (board,) = (again / "tensorboard").iterdir()
    assert board.name == "desirability_new_target__seed0"
    events = EventAccumulator(str(board))
    events.Reload()
    trained = first["subsystems"]["subsystem_1"]
    steps = trained["steps"] + sum(r["steps"] for r in trained["team_rounds"])  # the first stage's, then the team round's
    assert [e.step for e in events.Scalars("loss/subsystem_1")] == list(range(1, steps + 1))
    assert "final_loss/subsystem_1" in events.Tags()["scalars"]


def test_learned_from_reads_the_last_stages_networks(learned_run):
    from common.learned import load_learned

    run_dir, _ = learned_run
    continuous = load_entry_point("continuous")
    exp = continuous.build(continuous.shrink(compose_entry("continuous"), ()))
    for conditioned in (False, True):
        networks = load_learned(run_dir, exp, conditioned=conditioned)
        for j, network in networks.items():
            prefix = "conditioned_" if conditioned else ""
            saved = torch.load(run_dir / "learned" / "team_closed_loop" / f"{prefix}subsystem_{j}.pt", weights_only=True)["state_dict"]
            round_1 = torch.load(run_dir / "learned" / "team_round_1" / f"{prefix}subsystem_{j}.pt", weights_only=True)["state_dict"]
            assert all(torch.equal(v, saved[k]) for k, v in network.state_dict().items())
            assert not all(torch.equal(v, round_1[k]) for k, v in network.state_dict().items())  # the last stage trained


def test_without_the_last_stage_learned_from_reads_the_last_rounds_networks(tmp_path):
    from common.learned import load_learned
    from omegaconf import open_dict

    desirability = load_entry_point("desirability")
    run_dir = tmp_path / "run"
    cfg = desirability.shrink(compose_entry("desirability"), (), desirability.QUICK)  # quick's settings, then no last stage
    with open_dict(cfg):
        cfg.quick, cfg.learned.team_closed_loop.steps = False, 0
    desirability.run(cfg, run_dir)
    assert not (run_dir / "learned" / "team_closed_loop").exists()
    continuous = load_entry_point("continuous")
    exp = continuous.build(continuous.shrink(compose_entry("continuous"), ()))
    for j, network in load_learned(run_dir, exp).items():
        saved = torch.load(run_dir / "learned" / "team_round_1" / f"subsystem_{j}.pt", weights_only=True)["state_dict"]
        assert all(torch.equal(v, saved[k]) for k, v in network.state_dict().items())


def test_learned_values_of_another_problem_are_refused(learned_run, tmp_path):
    run_dir, _ = learned_run
    continuous = load_entry_point("continuous")
    with pytest.raises(continuous.ConfigError, match="learned_from"):
        continuous.run(compose_entry("continuous", "experiment=final_cost", f"learned_from={run_dir}", "sampled=false"), tmp_path)


@pytest.mark.parametrize(("overrides", "message"), [
    (["learned.starts.from_start=0.7", "learned.starts.from_region=0.5"], "from_start \\+ from_region"),
    (["learned.starts.from_region=1.5"], "from_region must be in"),
    (["learned.starts.region_latest=1.0"], "region_latest"),
    (["learned.region.low=[5.0, 5.0]"], "learned.region.low"),
    (["learned.team.closed_loop_noise=[1.0, -1.0, 0.0, 0.0]"], "learned.team.closed_loop_noise must give"),
    (["learned.team.lr=0"], "learned.team.lr must be positive"),
    (["learned.team.share=1.5"], "learned.team.share must be in"),
    (["learned.team.noise=[1.0]"], "learned.team.noise"),
    (["+learned.starts.from_strat=0.1"], r"learned.starts must have the keys .*: unknown \['from_strat'\], missing \[\]"),
    (["learned.network.depth=0"], "learned.network: width and depth must be >= 1"),
    (["learned.network.quadratic_degree=-1"], "learned.network: quadratic_degree must be an integer >= 0"),
    (["learned.training.seed=18446744073709551616"], r"learned.training.seed must be an integer in \[0, 2\*\*63\), got 18446744073709551616"),
])  # fmt: skip
def test_bad_learned_settings_are_one_clear_error(tmp_path, overrides, message):
    desirability = load_entry_point("desirability")
    with pytest.raises(desirability.ConfigError, match=message):
        desirability.run(compose_entry("desirability", *overrides), tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_main_job_trains_each_example_before_its_closed_loop():
    paper = load_entry_point("paper")
    steps = paper.commands("stamp", learned=True)
    assert paper.EXPERIMENTS.index("desirability_new_target") < paper.EXPERIMENTS.index("continuous_new_target")
    learned_dir = next(word.split("=", 1)[1] for word in steps["desirability_new_target"] if word.startswith("hydra.run.dir="))
    assert f"learned_from={learned_dir}" in steps["continuous_new_target"]
    assert not any(word.startswith("learned_from=") for word in paper.commands("stamp", learned=False)["continuous_final_cost"])


def test_main_job_passes_overrides_to_every_experiment():
    steps = load_entry_point("paper").commands("stamp", learned=True, overrides=["device=cuda", "dtype=float32"])
    assert set(steps) == set(load_entry_point("paper").EXPERIMENTS)
    assert all(line[-2:] == ["device=cuda", "dtype=float32"] for line in steps.values())


def test_main_job_schedule_gives_way_to_the_users_overrides():
    from common.overrides import check_brace_expanded

    paper = load_entry_point("paper")
    line = paper.commands("stamp", learned=True, overrides=["learned.starts.reference_episodes=4"])["desirability_new_target"]
    assert [w for w in line if w.startswith("learned.starts.reference_episodes=")] == ["learned.starts.reference_episodes=4"]
    check_brace_expanded(line[1:])
    # quick=true sets reference_episodes itself: the schedule is left out, so quick does not refuse it as the user's.
    line = paper.commands("stamp", learned=True, overrides=["quick=true"])["desirability_final_cost"]
    assert not set(paper.MAIN_JOB_SCHEDULE) & set(line) and line[-1] == "quick=true"


def test_main_job_puts_the_learned_runs_under_the_current_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    steps = load_entry_point("paper").commands("stamp", learned=True)
    learned_dir = tmp_path / "outputs" / "paper" / "stamp" / "desirability_new_target"
    assert f"hydra.run.dir={learned_dir}" in steps["desirability_new_target"]
    assert f"learned_from={learned_dir}" in steps["continuous_new_target"]


@pytest.mark.parametrize("override", ["experiment=final_cost", "hydra.run.dir=somewhere"])
def test_main_job_refuses_the_keys_it_sets_for_each_experiment(override, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["paper.py", "--only", "discrete", override])
    monkeypatch.setattr("subprocess.run", lambda *args, **kwargs: pytest.fail("an experiment was started"))
    with pytest.raises(SystemExit) as exit_info:
        load_entry_point("paper").main()
    assert exit_info.value.code == 2
    assert f"error: {override}: this script sets experiment and hydra.run.dir for each experiment itself" in capsys.readouterr().err


@pytest.mark.parametrize("example", ["new_target", "final_cost"])
def test_main_job_schedule_is_a_valid_training_config(example):
    """The main job's schedule (the default with fewer validation episodes) composes and passes TrainingConfig's checks."""
    paper, desirability = load_entry_point("paper"), load_entry_point("desirability")
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("desirability", overrides=[f"experiment={example}", *paper.MAIN_JOB_SCHEDULE])
    training = desirability.instantiate(cfg.learned.training, "learned.training")
    assert (training.steps, training.relative_entropy_steps, cfg.learned.team.rounds) == (200, 50, 0)
    assert cfg.learned.team_closed_loop.steps == 150 and cfg.learned.starts.reference_episodes == 1


def test_main_job_gives_each_experiment_the_overrides_its_configuration_takes():
    # quick=true and learned.* keys went to every experiment: the discrete one, which has neither,
    # refused them before anything ran ("Key 'quick' not in 'DiscreteConfig'").
    paper = load_entry_point("paper")
    overrides = ["quick=true", "seed=3", "controller.n_rollouts=8"]
    lines = paper.commands("stamp", learned=True, overrides=overrides, taken={})
    chosen = {name: lines[name] for name in ("discrete", "desirability_new_target", "continuous_new_target")}
    taken, refused = paper.taken_overrides(chosen, overrides)
    assert taken == {"discrete": ["seed=3"], "desirability_new_target": ["quick=true", "seed=3", "controller.n_rollouts=8"],
                     "continuous_new_target": ["quick=true", "seed=3", "controller.n_rollouts=8"]} and refused == {}
    steps = paper.commands("stamp", learned=True, overrides=overrides, taken=taken)
    assert steps["discrete"][-1] == "seed=3" and steps["continuous_new_target"][-3:] == overrides
    taken, refused = paper.taken_overrides({"discrete": lines["discrete"]}, ["no_such_key=1"])
    assert taken == {"discrete": []} and "Key 'no_such_key' is not in struct" in refused["no_such_key=1"] or "no_such_key" in refused["no_such_key=1"]
