"""One run of the continuous study on a tiny team: every mode, its recordings, reproducible draws, refusals."""

import pytest
import torch

from torch_lsoc.studies import NoiseStreams, continuous_study

from .test_continuous import problem


def test_one_run_gives_every_mode_over_its_episodes_and_saves_the_recordings(tmp_path):
    result = continuous_study(problem(), episodes=2, radius=2.5, streams=NoiseStreams(0), recordings_dir=tmp_path, progress=False)
    expected = {"component_1", "component_2", "online_composite_balanced", "replay_component_1", "replay_component_2",
                *(f"offline_composite_balanced{w}{d}" for w in ("", "_kernel_weights") for d in ("", "_recorded_disturbance"))}
    assert set(result.modes) == expected and all(m.seeds == 2 for m in result.modes.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"component_{f}_episode{e}.pt" for f in (1, 2) for e in (0, 1)]
    assert set(result.as_dict()) == {"modes", "weights", "open_loop_reference", "timings"}
    assert result.weights["balanced"]["2"] == pytest.approx(torch.softmax(problem().log_weights["balanced"][2], 0).tolist(), rel=1e-12)
    # The same streams draw the same run again.
    again = continuous_study(problem(), episodes=2, radius=2.5, streams=NoiseStreams(0), recordings_dir=tmp_path / "b", progress=False)
    assert torch.equal(again.trajectories["component_1"].states, result.trajectories["component_1"].states)


def test_a_study_with_nothing_to_run_is_refused():
    with pytest.raises(ValueError, match="nothing to run"):
        continuous_study(problem(), episodes=2, radius=2.5, streams=NoiseStreams(0), sampled=False)
