"""The learned-training study on a tiny team: what it trains and records, its validation against
the reference runs, resuming from its checkpoints, and its refusals."""

import math
from dataclasses import replace

import pytest
import torch

from torch_lsoc.continuous.learned import TrainingConfig, ValueTrainer
from torch_lsoc.studies import (
    LearnedTraining,
    NoiseStreams,
    TeamRounds,
    TrainingHooks,
    TrainingStarts,
    checkpoint_path,
    learned_training_study,
    reference_runs,
)

from .test_continuous import problem

F64 = torch.float64
STARTS = TrainingStarts(reference_episodes=1, reference_noise=[1.0, 1.0, 0.1, 0.1], from_start=0.5,
                        start_noise=[1.0, 1.0, 0.1, 0.1], from_region=0.25, region_latest=0.5)  # fmt: skip
TEAM = TeamRounds(rounds=1, episodes=2, targets=2, steps=2, relative_entropy_steps=0, lr=1e-3, share=1.0,
                  noise=[0.5, 0.5, 0.1, 0.1], closed_loop_noise=[0.1, 0.1, 0.0, 0.0], radius=2.5)  # fmt: skip


def spec(**changes) -> LearnedTraining:
    training = TrainingConfig(steps=4, paths=8, dt=0.5, relative_entropy_steps=2, relative_entropy_paths=4, checkpoint_every=2)
    base = LearnedTraining(network={"width": 8, "depth": 1}, training=training, starts=STARTS,
                           region=([5.0, 5.0, 0.0, -1.0], [40.0, 35.0, 3.0, 1.7]), conditioned=None, team=TEAM)  # fmt: skip
    return replace(base, **changes)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("learned")
    seen = {"started": [], "steps": {}, "team": []}
    hooks = TrainingHooks(started=lambda tag, r, training: seen["started"].append((tag, r, training.steps)),
                          step=lambda tag, step, record: seen["steps"].setdefault(tag, []).append(step),
                          team_success=lambda kind, index, success: seen["team"].append((kind, index, len(success))))  # fmt: skip
    result = learned_training_study(problem(), spec(), streams=NoiseStreams(0), folder=folder, hooks=hooks, progress=False)
    return folder, result, seen


def test_every_subsystem_trains_its_stages_and_writes_each_checkpoint(trained):
    folder, result, seen = trained
    assert list(result.subsystems) == ["subsystem_1", "subsystem_2", "subsystem_3"] and result.conditioned is False
    for j in (1, 2, 3):
        entry = result.subsystems[f"subsystem_{j}"]
        # steps: both phases' (path loss, then relative entropy); the round: its path-loss steps only.
        assert entry.steps == 4 + 2 and entry.relative_entropy_steps == 2 and [r["steps"] for r in entry.team_rounds] == [2]
        assert checkpoint_path(folder, j).is_file() and entry.checkpoint == str(checkpoint_path(folder, j, team_round=1))
        assert len(result.losses[f"subsystem_{j}"]) == 6 + 2  # every stage's steps, in order
        # The hook's step counts over the stages: the round's 2 steps follow the first training's 6.
        assert seen["steps"][f"subsystem_{j}"] == list(range(1, 9))
    assert [(tag, r) for tag, r, _ in seen["started"]] == [(f"subsystem_{j}", 0) for j in (1, 2, 3)] + [
        (f"subsystem_{j}", 1) for j in (1, 2, 3)]
    assert seen["team"] == [("components", 0, 2), ("components", 1, 2)]  # before the round and after it, per task
    assert [len(s) for s in result.team["components"]["success"]] == [2, 2]


def test_results_json_holds_every_entry_and_the_validation_of_component_networks(trained):
    _, result, _ = trained
    out = result.as_dict({"name": "tiny"})
    assert list(out) == ["subsystems", "conditioned", "team", "team_closed_loop", "reference", "timings", "config"]
    entry = out["subsystems"]["subsystem_1"]
    assert list(entry) == ["train_s", "wall_s", "steps", "relative_entropy_steps", "final_loss", "final_loss_per_task",
                           "final_relative_entropy", "team_rounds", "value_scale", "checkpoint", "V_rel_rms", "control_rel_l2"]
    assert len(entry["V_rel_rms"]) == 2 and all(math.isfinite(v) for v in entry["V_rel_rms"] + entry["control_rel_l2"])
    assert out["reference"]["episodes"] == 1 and out["timings"]["reference_s"] == out["reference"]["seconds"] > 0


def test_the_sampled_value_it_validates_against_is_the_path_integral_controllers_first_estimate(trained):
    """At ``t = 0``, ``V_sampled`` of subsystem 1 is ``−λ log Ẑ`` of a path-integral controller of
    task ``f`` acting from the start, built anew from the reference stream (agent 1 acts first)."""
    _, result, _ = trained
    p = problem()
    start = p.starts[[a - 1 for a in p.graph.subsystems()[1]]].flatten()
    for f in range(p.n_tasks):
        controller = p.build_controllers(NoiseStreams(0).generator("reference_controller", f), task=f)[1]
        expected = -p.noise.lam * controller.act(start, 0.0).log_z
        # The same draws in the same order: the same estimate to round-off (float64).
        assert result.along_reference["subsystem_1"]["V_sampled"][f][0] == pytest.approx(float(expected), rel=1e-12)
    assert len(reference_runs(p, 1, NoiseStreams(0))) == p.n_tasks
    assert result.times == pytest.approx([0.0, 0.5, 1.0, 1.5], abs=1e-12)


def test_a_study_started_again_on_its_folder_trains_nothing(trained, monkeypatch):
    folder, first, _ = trained

    def no_step(*_):
        raise AssertionError("a finished stage was trained again")

    monkeypatch.setattr(ValueTrainer, "loss", no_step)
    again = learned_training_study(problem(), spec(), streams=NoiseStreams(0), folder=folder, progress=False)
    for tag, entry in first.subsystems.items():
        assert again.subsystems[tag].summary == entry.summary
    assert again.team == {"components": {**first.team["components"], "seconds": again.team["components"]["seconds"]}}


@pytest.mark.parametrize(("changes", "message"), [
    ({"from_region": 1.5}, r"starts.from_region must be in \[0, 1\]"),
    ({"from_start": 0.7, "from_region": 0.5}, r"starts.from_start \+ from_region must be at most 1"),
    ({"region_latest": 1.0}, r"starts.region_latest must be in \[0, 1\)"),
    ({"reference_episodes": 0}, "starts.reference_episodes must be a positive integer"),
])  # fmt: skip
def test_bad_start_shares_are_refused_naming_them(changes, message):
    with pytest.raises(ValueError, match=message):
        replace(STARTS, **changes)


@pytest.mark.parametrize(("changes", "message"), [
    ({"region": ([5.0, 5.0], [40.0, 35.0, 3.0, 1.7])}, r"region.low must give one value per member state coordinate \(4\)"),
    ({"starts": replace(STARTS, start_noise=[1.0])}, r"starts.start_noise must give one value per member state coordinate"),
    ({"network": {"width": 0}}, "network: width and depth must be >= 1"),
    ({"team": replace(TEAM, lr=0.0)}, "team.lr must be positive"),
    ({"team": replace(TEAM, noise=[1.0])}, r"team.noise must give one s.d. >= 0 per agent state coordinate \(4\)"),
    # What the trainer refuses came after the reference episodes, with the folder's first files written.
    ({"training": replace(spec().training, relative_entropy_dt=0.3)}, r"training.relative_entropy_dt = 0.3 must divide duration"),
    ({"training": replace(spec().training, dt=0.3)}, r"training.dt = 0.3 must divide duration"),
    ({"training": replace(spec().training, exploration=(0.1, 0.2, 0.3))}, r"training.exploration: per-channel values"),
])  # fmt: skip
def test_settings_that_do_not_fit_are_refused_before_any_work(tmp_path, changes, message):
    state = torch.random.get_rng_state()
    with pytest.raises(ValueError, match=message):
        learned_training_study(problem(), spec(**changes), streams=NoiseStreams(0), folder=tmp_path, progress=False)
    assert not list(tmp_path.iterdir())
    assert torch.equal(torch.random.get_rng_state(), state)  # checking built a network without drawing from the caller's generator

