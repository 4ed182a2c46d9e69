"""Theorem 2 on estimates: closed-form nonlinear composite, and sample-level exactness."""

import pytest
import torch

from torch_lsoc._compose import kernel_log_weights, mixing_weights
from torch_lsoc.continuous import (
    ComposedFinalCost,
    ControlNoise,
    DistanceFinalCost,
    GoalDistanceCost,
    LinearSDE,
    PairDistanceCost,
    PathIntegralEstimator,
    QuadraticFinalCost,
    SumCost,
    TeamDynamics,
    compose_estimate,
    path_integral_estimate,
)
from torch_lsoc.models import Unicycle

from .oracles import F64, WalledFinalCost, brownian_control, brownian_log_z, control_standard_error, log_z_standard_error

SIGMA, LAM, TAU = 0.8, 1.0, 1.0
GOALS = torch.tensor([[1.5, 0.0], [-1.5, 0.5]], dtype=F64)
ALPHAS = torch.tensor([1.0, 1.5], dtype=F64)


def test_two_task_brownian_composite_matches_closed_form(generator):
    dynamics = LinearSDE.brownian(2, dtype=F64)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    est = PathIntegralEstimator(dynamics, noise, QuadraticFinalCost(GOALS, ALPHAS), horizon=4, dt=TAU / 4,
                                n_rollouts=100_000, generator=generator)
    log_weights = torch.log(torch.tensor([0.3, 0.7], dtype=F64))
    x = torch.tensor([0.2, 0.1], dtype=F64)  # between the goals: the composite is genuinely nonlinear here
    rollouts = est.sample(x)
    composite = compose_estimate(path_integral_estimate(rollouts, est.final_cost, LAM), log_weights)
    log_z_f = brownian_log_z(x, GOALS, ALPHAS, SIGMA, LAM, TAU)
    u_f = brownian_control(x, GOALS, ALPHAS.unsqueeze(-1), SIGMA, LAM, TAU)
    W = mixing_weights(log_z_f, log_weights)
    assert 0.2 < W[0] < 0.8
    exact_u = (W.unsqueeze(-1) * u_f).sum(0)
    exact_log_z = torch.logsumexp(log_weights + log_z_f, 0)
    # Sampling error only (EM exact for Brownian motion): 5 standard errors of the composite's estimators.
    assert abs(composite.log_z.item() - exact_log_z.item()) < 5 * log_z_standard_error(composite.log_sample_weights).item()
    se_u = control_standard_error(composite.log_sample_weights, rollouts.controls[0], composite.control)
    assert torch.all((composite.control - exact_u).abs() < 5 * se_u)
    assert torch.all(se_u < 0.02)


def assert_same(a, b, tol=1e-10):
    for name in ("log_z", "control", "ess", "control_sequence", "log_sample_weights"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert torch.allclose(x, y, rtol=tol, atol=tol), (name, (x - y).abs().max())


def test_composite_equals_path_integral_of_composed_final_cost_brownian(generator):
    dynamics = LinearSDE.brownian(2, dtype=F64)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    final = QuadraticFinalCost(torch.tensor([[1.5, 0.0], [-1.5, 0.5], [0.0, 2.0]], dtype=F64), torch.tensor([1.0, 1.5, 3.0], dtype=F64))
    est = PathIntegralEstimator(dynamics, noise, final, horizon=6, dt=0.1, n_rollouts=3000, generator=generator)
    log_weights = kernel_log_weights(final.targets, torch.tensor([0.5, 0.5], dtype=F64), precision=0.7)
    rollouts = est.sample(torch.tensor([[0.2, 0.1], [1.0, -1.0]], dtype=F64), proposal=lambda x, t: -0.3 * x)
    composite = compose_estimate(path_integral_estimate(rollouts, final, LAM), log_weights)
    direct = path_integral_estimate(rollouts, ComposedFinalCost(final, log_weights, LAM), LAM)
    assert_same(composite, direct)


def test_composite_equals_path_integral_of_composed_final_cost_unicycle_team(generator):
    # The paper's subsystem {1, 2, 3}: running cost shared, two targets, warm-start-like proposal.
    team = TeamDynamics.replicate(Unicycle(), 3)
    noise = ControlNoise(torch.tensor([1.0, 0.5] * 3, dtype=F64), lam=5.0)
    q = SumCost(GoalDistanceCost(3, [1], [[35.0, 20.0]], 0.9, 20.0, dtype=F64), PairDistanceCost(3, [[1, 0]], 1.5, 20.0, dtype=F64))
    targets = torch.tensor([[[35.0, 28.0]] * 3, [[35.0, 14.0]] * 3], dtype=F64)
    final = DistanceFinalCost(targets, scale=torch.tensor([10.0, 12.0], dtype=F64), offset=1.0, bonus=0.5)
    est = PathIntegralEstimator(team, noise, final, horizon=15, dt=0.1, n_rollouts=500, running_cost=q, generator=generator)
    x = torch.tensor([10, 10, 0.3, 0, 10, 30, 0.3, 0, 10, 20, 0.3, 0], dtype=F64)
    log_weights = kernel_log_weights(targets.flatten(1), torch.tensor([[35.0, 20.0]] * 3, dtype=F64).flatten(), precision=0.05)
    rollouts = est.sample(x, proposal=torch.full((15, 6), 0.1, dtype=F64))
    composite = compose_estimate(path_integral_estimate(rollouts, final, noise.lam), log_weights)
    direct = path_integral_estimate(rollouts, ComposedFinalCost(final, log_weights, noise.lam), noise.lam)
    assert_same(composite, direct)


def test_single_component_composes_to_itself(generator):
    dynamics = LinearSDE.brownian(2, dtype=F64)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    est = PathIntegralEstimator(dynamics, noise, QuadraticFinalCost(GOALS[:1], ALPHAS[:1]), horizon=3, dt=0.1, n_rollouts=100, generator=generator)
    e = est.estimate(torch.zeros(2, dtype=F64))
    assert_same(compose_estimate(e, torch.zeros(1, dtype=F64)), e, tol=1e-13)


def test_compose_estimate_rejects_wrong_number_of_weights(generator):
    dynamics = LinearSDE.brownian(2, dtype=F64)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    est = PathIntegralEstimator(dynamics, noise, QuadraticFinalCost(GOALS, ALPHAS), horizon=3, dt=0.1, n_rollouts=10, generator=generator)
    with pytest.raises(ValueError, match=r"log_weights must have shape \(2,\)"):
        compose_estimate(est.estimate(torch.zeros(2, dtype=F64)), torch.zeros(3, dtype=F64))


@pytest.mark.parametrize("weights", [[0.5, 0.5], [1.0, 0.0]], ids=["mixed", "one_hot"])
def test_where_every_weighted_component_is_unreachable_the_composite_is_the_rollouts_mean(generator, weights):
    # As one component there (path_integral_estimate): uniform weights, the rollouts' mean control, ESS 0; and
    # still, to round-off, the path-integral estimate of the composed final cost (+inf there too).
    est = PathIntegralEstimator(LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64)), WalledFinalCost(),
                                horizon=5, dt=0.01, n_rollouts=100, generator=generator, allow_unreachable=True)
    log_weights = torch.tensor(weights, dtype=F64).log()
    rollouts = est.sample(torch.tensor([[5.0], [-5.0]], dtype=F64))  # state 0: unreachable in both tasks
    composite = compose_estimate(path_integral_estimate(rollouts, est.final_cost, 1.0), log_weights)
    assert torch.isneginf(composite.log_z[0, 0]) and composite.ess[0, 0] == 0
    torch.testing.assert_close(composite.control_sequence[0, :, 0], rollouts.controls[:, 0].mean(1), rtol=1e-14, atol=1e-14)
    assert_same(composite, path_integral_estimate(rollouts, ComposedFinalCost(est.final_cost, log_weights, 1.0), 1.0))


@pytest.mark.parametrize(("weights", "message"), [
    ([0.0, torch.nan], "log_weights must be finite or -inf .*, got nan for task 1"),
    ([torch.inf, 0.0], "log_weights must be finite or -inf .*, got inf for task 0"),
    ([-torch.inf, -torch.inf], "log_weights are -inf for all 2 tasks"),
])
def test_log_weights_of_nan_plus_infinity_or_no_task_are_refused(generator, weights, message):
    est = PathIntegralEstimator(LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM),
                                QuadraticFinalCost(GOALS, ALPHAS), horizon=3, dt=0.1, n_rollouts=10, generator=generator)
    e, log_weights = est.estimate(torch.zeros(2, dtype=F64)), torch.tensor(weights, dtype=F64)
    with pytest.raises(ValueError, match=message):
        compose_estimate(e, log_weights)
    with pytest.raises(ValueError, match=message):
        ComposedFinalCost(est.final_cost, log_weights, LAM)
    assert_same(compose_estimate(e, torch.tensor([-torch.inf, 0.0], dtype=F64)), e.task(1), tol=1e-13)  # -inf leaves a task out


def test_a_final_cost_composed_at_another_lam_is_refused(generator):
    # Its path integral is another task's: the composite identity fails silently.
    final = QuadraticFinalCost(GOALS, ALPHAS)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    with pytest.raises(ValueError, match=f"final_cost is composed at lam = {2 * LAM}, but the noise's lam is {LAM}"):
        PathIntegralEstimator(LinearSDE.brownian(2, dtype=F64), noise, ComposedFinalCost(final, torch.zeros(2, dtype=F64), 2 * LAM),
                              horizon=3, dt=0.1, n_rollouts=10, generator=generator)
