"""Start and task distributions: draws inside their boxes, on their trajectories, mixed in proportion."""

import math

import pytest
import torch

from torch_lsoc.continuous.learned import BoxStarts, BoxTasks, GaussianStarts, MixedStarts, TrajectoryStarts

F64 = torch.float64


def test_box_draws_stay_in_the_box_and_tasks_repeat_for_every_member():
    g = torch.Generator().manual_seed(0)
    x, t = BoxStarts([0.0, -1.0], [1.0, 1.0], latest=2.0, dtype=F64).sample(1000, g)
    assert x.shape == (1000, 2) and t.shape == (1000,) and x.dtype == F64
    assert bool(((x >= torch.tensor([0.0, -1.0], dtype=F64)) & (x <= 1.0)).all()) and bool(((t >= 0) & (t <= 2.0)).all())
    params = BoxTasks([30.0, 10.0], [40.0, 32.0], repeat=3, dtype=F64).sample(5, g)
    assert params.shape == (5, 6) and torch.equal(params[:, :2], params[:, 2:4]) and torch.equal(params[:, :2], params[:, 4:])


def test_trajectory_starts_are_states_of_the_trajectories_at_their_times():
    g = torch.Generator().manual_seed(1)
    states = torch.randn(6, 3, 4, generator=g, dtype=F64)  # T+1 = 6 steps of E = 3 trajectories
    times = torch.linspace(0.0, 1.0, 6, dtype=F64)
    x, t = TrajectoryStarts(states, times).sample(200, g)
    step = torch.round(t * 5).long()
    assert bool((step < 5).all())  # the final state is never a start
    assert all(any(torch.equal(x[i], states[step[i], e]) for e in range(3)) for i in range(200))


def test_mixed_starts_draw_each_part_in_proportion():
    g = torch.Generator().manual_seed(2)
    left = GaussianStarts(torch.full((1,), -10.0, dtype=F64), torch.full((1,), 0.1, dtype=F64))
    right = GaussianStarts(torch.full((1,), 10.0, dtype=F64), torch.full((1,), 0.1, dtype=F64))
    x, _ = MixedStarts([left, right], weights=[1.0, 3.0]).sample(4000, g)
    share = (x[:, 0] > 0).double().mean().item()
    assert share == pytest.approx(0.75, abs=4 * (0.75 * 0.25 / 4000) ** 0.5)  # 4 s.e. of a binomial share
    with pytest.raises(ValueError, match="weights must be 2 non-negative numbers with a positive sum"):
        MixedStarts([left, right], weights=[0.0, 0.0])


def test_start_settings_that_are_not_numbers_are_refused():
    states, times = torch.zeros(3, 2, 2, dtype=F64), torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    with pytest.raises(ValueError, match="std must be finite, got nan"):
        TrajectoryStarts(states, times, math.nan)
    with pytest.raises(ValueError, match=r"times must be finite, got nan at index \(1,\)"):
        TrajectoryStarts(states, torch.tensor([0.0, math.nan, 1.0], dtype=F64))
    for latest in (math.nan, math.inf, -1.0):
        with pytest.raises(ValueError, match="latest must be finite and >= 0"):
            BoxStarts([0.0], [1.0], latest=latest, dtype=F64)
        with pytest.raises(ValueError, match="latest must be finite and >= 0"):
            GaussianStarts([0.0], [1.0], latest=latest, dtype=F64)
