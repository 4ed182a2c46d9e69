"""The team closed-loop stage of the learned-training study: it trains every network, writes them, resumes, and refuses bad settings."""

import pytest

from torch_lsoc.studies import NoiseStreams, TeamClosedLoop, TrainingHooks, closed_loop_checkpoint, learned_training_study

from .test_continuous import problem
from .test_learned_training import spec


def test_the_team_closed_loop_stage_trains_every_network_writes_them_and_resumes(tmp_path):
    seen = []
    hooks = TrainingHooks(closed_loop=lambda kind, step, record: seen.append((kind, step, sorted(record["cost"]))))
    stage = TeamClosedLoop(steps=3, paths=4, lr=1e-3, lr_final=1e-4)
    result = learned_training_study(problem(), spec(team=None, team_closed_loop=stage), streams=NoiseStreams(0), folder=tmp_path,
                                    hooks=hooks, progress=False)  # fmt: skip
    assert seen == [("components", step, [1, 2, 3]) for step in (1, 2, 3)]
    record = result.team_closed_loop["components"]
    assert record["steps"] == 3 and len(record["loss"]) == 3 and sorted(record["cost"]) == ["1", "2", "3"]
    for j in (1, 2, 3):
        assert result.subsystems[f"subsystem_{j}"].checkpoint == str(closed_loop_checkpoint(tmp_path, j))
        assert closed_loop_checkpoint(tmp_path, j).is_file()
    # Started again in the same folder: every stage resumes from its checkpoints and nothing trains.
    seen.clear()
    again = learned_training_study(problem(), spec(team=None, team_closed_loop=stage), streams=NoiseStreams(0), folder=tmp_path,
                                   hooks=hooks, progress=False)  # fmt: skip
    assert seen == [] and again.team_closed_loop["components"]["loss"] == record["loss"]


def test_a_bad_team_closed_loop_setting_is_refused_before_training(tmp_path):
    for bad, message in ((TeamClosedLoop(steps=-1, paths=4, lr=1e-3, lr_final=1e-4), "steps must be a non-negative"),
                         (TeamClosedLoop(steps=2, paths=0, lr=1e-3, lr_final=1e-4), "paths must be a positive"),
                         (TeamClosedLoop(steps=2, paths=4, lr=0.0, lr_final=1e-4), "lr and lr_final must be positive")):
        with pytest.raises(ValueError, match=message):
            learned_training_study(problem(), spec(team_closed_loop=bad), streams=NoiseStreams(0), folder=tmp_path, progress=False)
        assert not any(tmp_path.iterdir())
