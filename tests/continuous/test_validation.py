"""Bad inputs are rejected before any work, with errors that name what was expected and what came."""

import math

import pytest
import torch

from torch_lsoc.continuous import (
    ControlNoise,
    DistanceFinalCost,
    GoalDistanceCost,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticFinalCost,
    TeamDynamics,
)
from torch_lsoc.models import Unicycle

from .oracles import F64


def estimator(**overrides):
    kw = dict(
        dynamics=LinearSDE.brownian(2, dtype=F64),
        noise=ControlNoise(torch.tensor([0.5, 0.5], dtype=F64)),
        final_cost=QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), 1.0),
        horizon=5, dt=0.1, n_rollouts=8,
    )
    kw.update(overrides)
    return PathIntegralEstimator(kw.pop("dynamics"), kw.pop("noise"), kw.pop("final_cost"), **kw)


@pytest.mark.parametrize("sigma, match", [
    ([0.5, 0.0], "positive on every control channel"),
    ([0.5, -1.0], "positive on every control channel"),
    ([[1.0, 2.0], [0.5, 1.0]], "non-singular"),
    ([0.5, math.nan], "finite"),
    (0.5, r"\(nu,\) per channel"),
])
def test_non_positive_or_singular_noise(sigma, match):
    with pytest.raises(ValueError, match=match):
        ControlNoise(torch.tensor(sigma, dtype=F64))


def test_lsoc_condition_checked_once_at_construction():
    sigma = torch.tensor([0.5, 2.0], dtype=F64)
    ok = ControlNoise(sigma, lam=2.0, control_weight=torch.diag(2.0 / sigma**2))
    assert torch.allclose(ok.control_weight @ ok.covariance, 2.0 * torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match="LSOC condition"):
        ControlNoise(sigma, lam=1.0, control_weight=torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match=r"control_weight R must have shape \(2, 2\)"):
        ControlNoise(sigma, control_weight=torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="lam must be finite and positive"):
        ControlNoise(sigma, lam=0.0)


@pytest.mark.parametrize("name, value, match", [
    ("horizon", 0, "horizon must be a positive integer"),
    ("horizon", -3, "horizon must be a positive integer"),
    ("horizon", 2.5, "horizon must be a positive integer"),
    ("dt", 0.0, "dt must be finite and positive"),
    ("dt", -0.1, "dt must be finite and positive"),
    ("n_rollouts", 0, "n_rollouts must be a positive integer"),
])
def test_bad_horizon_step_or_rollout_count(name, value, match):
    with pytest.raises(ValueError, match=match):
        estimator(**{name: value})


def test_dimension_mismatches_name_both_sides():
    with pytest.raises(ValueError, match="noise has nu = 3 control channels but dynamics has nu = 2"):
        estimator(noise=ControlNoise(torch.ones(3, dtype=F64)))
    with pytest.raises(ValueError, match="final_cost acts on nx = 3 states but dynamics has nx = 2"):
        estimator(final_cost=QuadraticFinalCost(torch.zeros(1, 3, dtype=F64), 1.0))
    est = estimator()
    with pytest.raises(ValueError, match=r"x must have shape \(\*B, nx\) with nx = 2, got \(3,\)"):
        est.estimate(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"proposal must have shape \(T, nu\) = \(5, 2\)"):
        est.estimate(torch.zeros(2, dtype=F64), proposal=torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"targets must have shape \(\*, \*, 2\) \(F, M, 2\)"):
        DistanceFinalCost(torch.zeros(2, 3, dtype=F64), 1.0)
    with pytest.raises(ValueError, match=r"weights must have shape \(2,\) \(one per term\)"):
        GoalDistanceCost(3, [0, 1], torch.zeros(2, 2, dtype=F64), torch.ones(3, dtype=F64))


def test_nan_states_and_proposals():
    est = estimator()
    with pytest.raises(ValueError, match=r"x \(state\) must be finite, got nan at index \(1,\)"):
        est.estimate(torch.tensor([0.0, math.nan], dtype=F64))
    with pytest.raises(ValueError, match="proposal must be finite"):
        est.estimate(torch.zeros(2, dtype=F64), proposal=torch.full((5, 2), math.inf, dtype=F64))


def test_dtype_mismatches_name_both_dtypes():
    est = estimator()
    with pytest.raises(TypeError, match="dtype mismatch: noise is torch.float64 but x is torch.float32"):
        est.estimate(torch.zeros(2, dtype=torch.float32))
    with pytest.raises(TypeError, match="dtype mismatch: noise is torch.float32 but dynamics is torch.float64"):
        estimator(noise=ControlNoise(torch.tensor([0.5, 0.5], dtype=torch.float32)))
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        est.estimate(torch.zeros(2, dtype=torch.int64))
    with pytest.raises(TypeError, match="dtype mismatch: x is torch.float64 but proposal is torch.float32"):
        est.estimate(torch.zeros(2, dtype=F64), proposal=torch.zeros(5, 2))


def test_unicycle_team_estimator_accepts_any_float_dtype_of_its_parts():
    team = TeamDynamics.replicate(Unicycle(), 2)
    for dtype in (torch.float32, F64):
        est = PathIntegralEstimator(team, ControlNoise(torch.ones(4, dtype=dtype)),
                                    DistanceFinalCost(torch.zeros(1, 2, 2, dtype=dtype), 1.0),
                                    horizon=3, dt=0.1, n_rollouts=4)
        assert est.estimate(torch.zeros(8, dtype=dtype)).control.dtype == dtype


def test_parts_built_with_mixed_dtypes_are_rejected():
    from torch_lsoc.continuous import PairDistanceCost, SumCost

    mixed = SumCost(GoalDistanceCost(2, [0], [[1.0, 1.0]], 1.0, dtype=F64), PairDistanceCost(2, [[0, 1]], 1.0, dtype=torch.float32))
    with pytest.raises(TypeError, match="SumCost mixes dtypes"):
        PathIntegralEstimator(TeamDynamics.replicate(Unicycle(), 2), ControlNoise(torch.ones(4, dtype=F64)),
                              DistanceFinalCost(torch.zeros(1, 2, 2, dtype=F64), 1.0), horizon=3, dt=0.1, n_rollouts=4,
                              running_cost=mixed)


def test_cost_output_shapes_are_probed_at_construction():
    class Flat:
        n_tasks, nx = 2, 2

        def __call__(self, x):
            return x.sum(-1)

    with pytest.raises(ValueError, match=r"final_cost must map \(\*B, nx\) to \(F, \*B\) = \(2, 2\)"):
        estimator(final_cost=Flat())
    with pytest.raises(ValueError, match=r"running_cost must map \(\*B, nx\) to \(\*B,\) = \(2,\)"):
        estimator(running_cost=lambda x, t: x)
