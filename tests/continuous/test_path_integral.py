"""Path-integral estimator against closed forms (docs/math.md §2), importance sampling, ESS, batching."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torch_lsoc.continuous import (
    ControlNoise,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticCost,
    QuadraticFinalCost,
    Rollouts,
    effective_sample_size,
    path_integral_estimate,
    sample_rollouts,
)

from .oracles import F64, brownian_control, brownian_log_z, control_standard_error, log_z_standard_error

SIGMA, LAM, TAU = 0.8, 1.0, 1.0
GOALS = torch.tensor([[1.0, -0.5], [-1.0, 1.0]], dtype=F64)
ALPHAS = torch.tensor([2.0, 0.5], dtype=F64)
X = torch.tensor([0.3, 0.2], dtype=F64)


def brownian_estimator(generator, n_rollouts=100_000, steps=4, dtype=F64, lam=LAM):
    # Euler–Maruyama is exact for Brownian motion, so only sampling error remains.
    dynamics = LinearSDE.brownian(2, dtype=dtype)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=dtype), lam)
    final = QuadraticFinalCost(GOALS.to(dtype), ALPHAS.to(dtype))
    return PathIntegralEstimator(dynamics, noise, final, horizon=steps, dt=TAU / steps, n_rollouts=n_rollouts, generator=generator)


@pytest.mark.parametrize("lam", [1.0, 2.5])
def test_brownian_log_z_and_control_match_closed_form(generator, lam):
    est = brownian_estimator(generator, lam=lam)
    rollouts = est.sample(X)
    e = path_integral_estimate(rollouts, est.final_cost, lam)
    log_z = brownian_log_z(X, GOALS, ALPHAS, SIGMA, lam, TAU)
    u = brownian_control(X, GOALS, ALPHAS.unsqueeze(-1), SIGMA, lam, TAU)
    # Sampling error only (EM exact here): 5 standard errors of the self-normalised estimators.
    assert torch.all((e.log_z - log_z).abs() < 5 * log_z_standard_error(e.log_sample_weights))
    se_u = control_standard_error(e.log_sample_weights, rollouts.controls[0], e.control)
    assert torch.all((e.control - u).abs() < 5 * se_u)
    assert torch.all(se_u < 0.02)  # the check above is not vacuous


def test_importance_sampling_open_loop_and_feedback_proposals_give_same_log_z(generator):
    est = brownian_estimator(generator)
    log_z = brownian_log_z(X, GOALS, ALPHAS, SIGMA, LAM, TAU)
    u = brownian_control(X, GOALS, ALPHAS.unsqueeze(-1), SIGMA, LAM, TAU)
    constant = torch.tensor([[0.6, -0.4]], dtype=F64).expand(est.horizon, 2)
    for proposal in (constant, lambda x, t: -0.5 * x):
        rollouts = est.sample(X, proposal=proposal)
        e = path_integral_estimate(rollouts, est.final_cost, LAM)
        # Sampling error only: the Girsanov terms make the estimator unbiased for any proposal.
        assert torch.all((e.log_z - log_z).abs() < 5 * log_z_standard_error(e.log_sample_weights))
        se_u = control_standard_error(e.log_sample_weights, rollouts.controls[0], e.control)
        assert torch.all((e.control - u).abs() < 5 * se_u)


def test_float32_estimate_follows_dtype_and_matches_closed_form(generator):
    est = brownian_estimator(generator, n_rollouts=50_000, dtype=torch.float32)
    e = est.estimate(X.float())
    assert e.log_z.dtype == e.control.dtype == e.ess.dtype == torch.float32
    log_z = brownian_log_z(X, GOALS, ALPHAS, SIGMA, LAM, TAU).float()
    # Sampling error (5 standard errors) plus float32 round-off in the sums (1e-4).
    assert torch.all((e.log_z - log_z).abs() < 5 * log_z_standard_error(e.log_sample_weights) + 1e-4)


class LinearQuadratic:
    """``dx = Ax dt + B(u dt + σ dw)``, ``q = ½xᵀQx``, ``h = ½xᵀQ_f x``: Riccati solved finely by scipy."""

    A = np.array([[0.0, 1.0], [-1.0, -0.2]])
    B = np.array([[0.0], [1.0]])
    Q = np.diag([1.0, 0.5])
    Qf = np.diag([2.0, 1.0])
    sigma, lam, T = 0.7, 0.5, 1.0
    x = torch.tensor([1.0, -0.5], dtype=F64)

    def __init__(self):
        R = self.lam / self.sigma**2
        A, B, Q = self.A, self.B, self.Q
        cov = self.sigma**2 * B @ B.T

        def rhs(t, y):
            P = y[:4].reshape(2, 2)
            return np.concatenate([(-(A.T @ P + P @ A - P @ B @ B.T @ P / R + Q)).ravel(), [-0.5 * np.trace(cov @ P)]])

        self.solution = solve_ivp(rhs, [self.T, 0.0], np.concatenate([self.Qf.ravel(), [0.0]]),
                                  rtol=1e-12, atol=1e-12, dense_output=True)
        self.R = R
        P0, c0 = self.P(0.0), self.solution.sol(0.0)[4]
        x = self.x.numpy()
        self.log_z = -(0.5 * x @ P0 @ x + c0) / self.lam
        self.control = float(-(B.T @ P0 @ x)[0] / R)

    def P(self, t):
        return self.solution.sol(t)[:4].reshape(2, 2)

    def feedback(self, x, t):
        """The exact optimal control ``−R⁻¹BᵀP(t)x``: ``(…, 2) -> (…, 1)``."""
        return -(x @ torch.tensor(self.P(t) @ self.B)) / self.R

    def estimator(self, dt, n_rollouts, generator):
        dynamics = LinearSDE(torch.tensor(self.A), torch.tensor(self.B))
        noise = ControlNoise(torch.tensor([self.sigma], dtype=F64), self.lam)
        final = QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), matrix=torch.tensor(self.Qf))
        return PathIntegralEstimator(dynamics, noise, final, horizon=round(self.T / dt), dt=dt,
                                     n_rollouts=n_rollouts, running_cost=QuadraticCost(torch.tensor(self.Q)), generator=generator)


@pytest.fixture(scope="module")
def lq():
    return LinearQuadratic()


def test_linear_quadratic_value_matches_riccati(lq, generator):
    dt = 0.01
    e = lq.estimator(dt, 20_000, generator).estimate(lq.x)
    # Sampling (5 s.e.) plus the Euler–Maruyama/left-point bias, first order: measured ≈ 1.0·dt here, bounded by 2·dt.
    assert abs(e.log_z.item() - lq.log_z) < 5 * log_z_standard_error(e.log_sample_weights).item() + 2 * dt


def test_linear_quadratic_control_matches_riccati(lq, generator):
    dt = 0.02
    est = lq.estimator(dt, 200_000, generator)
    rollouts = est.sample(lq.x)
    e = path_integral_estimate(rollouts, est.final_cost, lq.lam)
    se = control_standard_error(e.log_sample_weights, rollouts.controls[0], e.control).item()
    # Sampling (5 s.e. ≈ 0.06) plus the O(dt) time-step bias (≈ 1% of u here, bounded by 2·dt·|u|).
    assert abs(e.control.item() - lq.control) < 5 * se + 2 * dt * abs(lq.control)


def test_optimal_feedback_proposal_has_full_ess_and_first_order_bias(lq, generator):
    errors = []
    for dt in (0.02, 0.01):
        e = lq.estimator(dt, 20_000, generator).estimate(lq.x, proposal=lq.feedback)
        # With the exact optimal control as proposal, S̃ is nearly constant: ESS ≈ K.
        assert e.ess.item() > 0.99 * 20_000
        errors.append(e.log_z.item() - lq.log_z)
    # Sampling error here is ~3e-4 (ESS ≈ K); halving dt must halve the bias (first order).
    assert 0.35 < errors[1] / errors[0] < 0.65
    assert abs(errors[1]) < 2 * 0.01


def test_ess_formula_matches_direct_computation():
    gen = torch.Generator().manual_seed(0)
    log_w = torch.randn(3, 1000, generator=gen, dtype=F64) * torch.tensor([[0.1], [3.0], [30.0]], dtype=F64) - 900.0
    w = torch.softmax(log_w, -1)
    assert torch.allclose(effective_sample_size(log_w), 1 / (w**2).sum(-1), rtol=1e-12)
    assert effective_sample_size(torch.zeros(50, dtype=F64)).item() == pytest.approx(50.0, rel=1e-12)
    assert effective_sample_size(torch.tensor([0.0, -1e4, -1e4], dtype=F64)).item() == pytest.approx(1.0, rel=1e-12)


def test_the_estimates_ess_is_that_of_its_log_weights(generator):
    est = brownian_estimator(generator, n_rollouts=3000)
    rollouts = est.sample(torch.tensor([[0.3, 0.2], [-1.0, 0.5]], dtype=F64), proposal=torch.full((est.horizon, 2), 0.3, dtype=F64))
    e = path_integral_estimate(rollouts, est.final_cost, LAM)
    log_w = -(rollouts.running_cost + rollouts.girsanov_cost + est.final_cost(rollouts.final_states)) / LAM
    assert e.ess.shape == (2, 2)
    torch.testing.assert_close(e.ess, effective_sample_size(log_w), rtol=1e-12, atol=0)


def test_tasks_batched_equal_per_task(generator):
    est = brownian_estimator(generator, n_rollouts=2000)
    rollouts = est.sample(X, proposal=torch.full((est.horizon, 2), 0.3, dtype=F64))
    batched = path_integral_estimate(rollouts, est.final_cost, LAM)
    for f in range(2):
        alone = path_integral_estimate(rollouts, QuadraticFinalCost(GOALS[f:f + 1], ALPHAS[f:f + 1]), LAM)
        one = batched.task(f)
        for a, b in zip((one.log_z, one.control, one.ess, one.control_sequence), (alone.log_z, alone.control, alone.ess, alone.control_sequence), strict=True):
            assert torch.allclose(a, b, rtol=1e-13, atol=1e-13)


def test_start_states_batched_equal_per_state(generator):
    est = brownian_estimator(generator, n_rollouts=500)
    states = torch.tensor([[0.3, 0.2], [-1.0, 0.5], [2.0, 2.0]], dtype=F64)
    singles = [est.sample(x) for x in states]
    stacked = Rollouts(
        torch.stack([r.final_states for r in singles]), torch.stack([r.running_cost for r in singles]),
        torch.stack([r.girsanov_cost for r in singles]), torch.stack([r.controls for r in singles], dim=1),
        None, 0.0, est.dt,
    )
    batched = path_integral_estimate(stacked, est.final_cost, LAM)
    assert batched.log_z.shape == (2, 3) and batched.control_sequence.shape == (2, est.horizon, 3, 2)
    for b, r in enumerate(singles):
        one = path_integral_estimate(r, est.final_cost, LAM)
        assert torch.allclose(batched.log_z[:, b], one.log_z, rtol=1e-13)
        assert torch.allclose(batched.control_sequence[:, :, b], one.control_sequence, rtol=1e-12, atol=1e-13)
    assert est.estimate(states).log_z.shape == (2, 3)


def test_estimator_follows_the_device_of_its_parts(device):
    gen = torch.Generator(device=device).manual_seed(0)
    dynamics = LinearSDE.brownian(2, dtype=F64, device=device)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64, device=device), LAM)
    est = PathIntegralEstimator(dynamics, noise, QuadraticFinalCost(GOALS.to(device), ALPHAS.to(device)), horizon=4,
                                dt=TAU / 4, n_rollouts=50_000, generator=gen)
    e = est.estimate(X.to(device))
    assert e.log_z.device.type == e.control.device.type == device.type
    log_z = brownian_log_z(X, GOALS, ALPHAS, SIGMA, LAM, TAU)
    # Sampling error only: 5 standard errors.
    assert torch.all((e.log_z.cpu() - log_z).abs() < 5 * log_z_standard_error(e.log_sample_weights.cpu()))


class WallFinalCost:
    """One task whose final cost is ``+inf`` beyond ``x_0 = 5`` (``nan`` beyond 50), 0 elsewhere."""

    n_tasks, nx = 1, 2

    def __call__(self, x):
        h = torch.where(x[..., 0] > 5, torch.inf, 0.0)
        return torch.where(x[..., 0] > 50, torch.nan, h).unsqueeze(0)


def test_a_state_where_every_rollout_has_infinite_cost_is_named(generator):
    dynamics, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.full((2,), 0.1, dtype=F64), LAM)
    x = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 1.0]], dtype=F64)
    strict = PathIntegralEstimator(dynamics, noise, WallFinalCost(), horizon=2, dt=0.1, n_rollouts=16, generator=generator)
    with pytest.raises(ValueError, match=r"every one of the K = 16 rollouts has infinite cost for task 0 at batch index \(1,\)"):
        strict.estimate(x)
    with pytest.raises(ValueError, match=r"log Ẑ is NaN for task 0 at batch index \(0,\)"):
        strict.estimate(torch.tensor([[60.0, 0.0]], dtype=F64))
    lenient = PathIntegralEstimator(dynamics, noise, WallFinalCost(), horizon=2, dt=0.1, n_rollouts=16, generator=generator,
                                    allow_unreachable=True)
    rollouts = lenient.sample(x)
    e = path_integral_estimate(rollouts, lenient.final_cost, LAM)
    assert torch.isneginf(e.log_z[0, 1]) and torch.isfinite(e.log_z[0, [0, 2]]).all()
    # No sample is better than another there: uniform weights, the rollouts' mean control, ESS 0.
    torch.testing.assert_close(e.control[0, 1], rollouts.controls[0, 1].mean(0), rtol=1e-14, atol=1e-14)
    assert e.ess[0, 1] == 0 and torch.isfinite(e.control).all() and torch.isfinite(e.log_sample_weights).all()
    assert torch.isneginf(lenient.estimate(x).log_z[0, 1])


class MinusInfinityFinalCost:
    """One task: ``½‖x‖²``, but ``-inf`` beyond ``x_0 = 5`` (a faulty cost)."""

    n_tasks, nx = 1, 2

    def __call__(self, x):
        return torch.where(x[..., 0] > 5, -torch.inf, 0.5 * (x * x).sum(-1)).unsqueeze(0)


def test_a_cost_of_minus_infinity_is_named_not_returned_as_log_z_plus_infinity(generator):
    dynamics, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.full((2,), 0.1, dtype=F64), LAM)
    estimator = PathIntegralEstimator(dynamics, noise, MinusInfinityFinalCost(), horizon=2, dt=0.1, n_rollouts=16,
                                      generator=generator, allow_unreachable=True)
    with pytest.raises(ValueError, match=r"log Ẑ is \+inf for task 0 at batch index \(1,\): a running or final cost returned -inf"):
        estimator.estimate(torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=F64))


@pytest.mark.parametrize("lam", [0.0, -1.0, math.nan, math.inf])
def test_path_integral_estimate_refuses_a_temperature_that_is_not_positive(generator, lam):
    dynamics, noise = LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64))
    rollouts = sample_rollouts(dynamics, noise, torch.ones(1, dtype=F64), dt=0.1, horizon=3, n_rollouts=8, generator=generator)
    with pytest.raises(ValueError, match="lam must be finite and positive"):
        path_integral_estimate(rollouts, QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), weight=1.0), lam)


def test_an_estimate_at_another_lam_than_the_rollouts_noise_is_refused(generator):
    # The Girsanov term holds R = λ(σσᵀ)⁻¹ of the noise's λ: weighted at another λ the estimate
    # was silently of no LSOC problem.
    est = brownian_estimator(generator, n_rollouts=50)
    rollouts = est.sample(torch.zeros(2, dtype=F64), proposal=torch.ones(est.horizon, 2, dtype=F64))
    assert rollouts.lam == est.noise.lam
    with pytest.raises(ValueError, match=rf"lam = {2 * LAM} but the rollouts were drawn with noise of lam = {LAM}"):
        path_integral_estimate(rollouts, est.final_cost, 2 * LAM)


def test_a_plain_callable_final_cost_gives_the_same_estimate_as_its_class():
    # The documented h: (*B, nx) -> (F, *B) as a plain function raised AttributeError ('n_tasks').
    def plain(x):
        return 0.5 * ALPHAS.view(2, *(1,) * (x.ndim - 1)) * ((x.unsqueeze(0) - GOALS.view(2, *(1,) * (x.ndim - 1), 2)) ** 2).sum(-1)

    ours = brownian_estimator(torch.Generator().manual_seed(3), n_rollouts=200)
    dynamics, noise = ours.dynamics, ours.noise
    theirs = PathIntegralEstimator(dynamics, noise, plain, horizon=ours.horizon, dt=ours.dt, n_rollouts=200,
                                   generator=torch.Generator().manual_seed(3))
    assert theirs.n_tasks == 2
    a, b = ours.estimate(X), theirs.estimate(X)
    # Same rollouts, the same costs up to rounding: agreement to a few roundings of log Z.
    assert torch.allclose(a.log_z, b.log_z, rtol=1e-13, atol=1e-13)
    assert torch.allclose(a.control, b.control, rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match=r"final_cost must map \(\*B, nx\) to \(F, \*B\)"):
        PathIntegralEstimator(dynamics, noise, lambda x: x.sum(-1), horizon=2, dt=0.1, n_rollouts=4)
