"""The continuous study's pieces on a tiny team: the problem, and an exact open-loop oracle."""

from functools import partial

import pytest
import torch

from torch_lsoc import kernel_log_weights
from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, subsystem_controllers
from torch_lsoc.models import Unicycle, UnicycleTeam
from torch_lsoc.studies import ContinuousProblem, NoiseStreams, open_loop_reference

from ..continuous.team_fixtures import GOAL, GRAPH, STARTS, TARGETS

F64 = torch.float64


def problem(disturbance=(0.05, 0.025), n_steps=4, sigma=(1.0, 0.5)):
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, TARGETS, pairs=[(1, 2)], final_cost=partial(DistanceFinalCost, scale=10.0))
    controllers = partial(subsystem_controllers, n_rollouts=8, horizon=3, dt=0.5)
    log_weights = {"balanced": team.kernel_log_weights(partial(kernel_log_weights, precision=0.02), GOAL)}
    noise = ControlNoise(torch.tensor(sigma, dtype=F64), 5.0)
    return ContinuousProblem(team, Unicycle(), controllers, GOAL, log_weights, noise, torch.tensor(disturbance, dtype=F64), 0.5, n_steps,
                             0.5 * n_steps)


def test_without_disturbance_the_straight_line_plan_lands_on_every_target():
    # Constant speed and heading: Euler–Maruyama integrates the straight line exactly.
    reference = open_loop_reference(problem(disturbance=(0.0, 0.0)), GOAL.expand(3, 2), 1e-9, 5, NoiseStreams(0))
    assert reference.straight_line_success == 1.0 and reference.along_track_sd == 0.0 and reference.along_track_bound == 1.0


def test_the_along_track_sd_is_sigma_t_to_the_three_halves_over_root_3():
    reference = open_loop_reference(problem(), GOAL.expand(3, 2), 2.5, 5, NoiseStreams(0))
    assert reference.along_track_sd == pytest.approx(0.05 * 2.0**1.5 / 3**0.5, rel=1e-15)


def test_a_non_diagonal_model_noise_is_refused():
    """The path-integral controllers take one σ per channel: a coupled σ would lose its off-diagonal part."""
    with pytest.raises(ValueError, match="must be per channel"):
        problem(sigma=[[1.0, 0.0], [0.3, 0.5]])
