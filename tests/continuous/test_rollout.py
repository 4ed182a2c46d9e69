"""Euler–Maruyama rollouts: left-point running cost, Girsanov terms, generator determinism."""

import math
from statistics import NormalDist

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE, TeamDynamics, sample_rollouts
from torch_lsoc.continuous._rollout import INVERSE_CDF_MIN, centred_uniforms, normal_quantile_, standard_normal
from torch_lsoc.models import Unicycle

from .oracles import F64

EPS = torch.finfo(F64).eps


def brownian(nu=2):
    return LinearSDE.brownian(nu, dtype=F64), ControlNoise(torch.full((nu,), 0.5, dtype=F64), 1.0)


def test_running_cost_uses_left_point_rule():
    dyn, noise = brownian()
    T, dt, t0 = 7, 0.1, 0.3
    r = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), dt=dt, horizon=T, n_rollouts=4, t0=t0,
                        running_cost=lambda x, t: torch.full(x.shape[:-1], t, dtype=x.dtype))
    left_point = dt * sum(t0 + i * dt for i in range(T))
    assert torch.allclose(r.running_cost, torch.full((4,), left_point, dtype=F64), rtol=1e-14)


def test_paths_follow_euler_maruyama_with_noise_in_control_channels():
    team = TeamDynamics.replicate(Unicycle(), 2)
    noise = ControlNoise(torch.tensor([0.3, 0.2, 0.3, 0.2], dtype=F64), 1.0)
    x0 = torch.tensor([0.0, 0.0, 1.0, 0.5, 3.0, 1.0, 0.5, -0.2], dtype=F64)
    r = sample_rollouts(team, noise, x0, dt=0.05, horizon=5, n_rollouts=3, store_states=True,
                        generator=torch.Generator().manual_seed(0))
    x = r.states[0]
    for i in range(5):
        x = x + (team.drift(x, 0.05 * i) + team.apply_control(x, r.controls[i])) * 0.05
        assert torch.allclose(r.states[i + 1], x, atol=1e-14)
    assert torch.equal(r.final_states, r.states[-1])
    positions_noise_free = r.states[1, :, [0, 1, 4, 5]] - x0[[0, 1, 4, 5]]
    assert torch.allclose(positions_noise_free, (team.drift(x0, 0.0) * 0.05)[[0, 1, 4, 5]].expand(3, 4), atol=1e-15)


@pytest.mark.parametrize("sigma", [[0.5, 0.5], [[0.5, 0.0], [0.3, 0.4]]], ids=["diagonal", "full"])
def test_girsanov_term_open_loop_equals_feedback_path_and_formula(sigma):
    dyn, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.tensor(sigma, dtype=F64), 1.0)
    T, dt = 6, 0.2
    u_hat = torch.tensor([[0.4, -0.2]], dtype=F64).expand(T, 2)
    kw = dict(dt=dt, horizon=T, n_rollouts=5)
    open_loop = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), proposal=u_hat, generator=torch.Generator().manual_seed(3), **kw)
    feedback = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), proposal=lambda x, t: u_hat[0].expand(x.shape[0], 2),
                               generator=torch.Generator().manual_seed(3), **kw)
    assert torch.allclose(open_loop.girsanov_cost, feedback.girsanov_cost, rtol=1e-13)
    assert torch.allclose(open_loop.controls, feedback.controls, rtol=1e-13)
    # ∫ ½ûᵀRû dt + ∫ ûᵀRσ dw with σ dw = (v − û) dt recovered from the applied controls.
    R = noise.control_weight
    sigma_dw = (open_loop.controls - u_hat.unsqueeze(1)) * dt
    expected = 0.5 * dt * T * (u_hat[0] @ R @ u_hat[0]) + (sigma_dw @ R @ u_hat[0]).sum(0)
    assert torch.allclose(open_loop.girsanov_cost, expected, rtol=1e-12)


def test_per_state_open_loop_proposal_is_time_first_and_matches_feedback():
    """A ``(T, *B, nu)`` proposal gives start state ``b`` its own sequence ``proposal[:, b]``: the
    same rollouts as the feedback form that looks the row up (same draws, round-off only)."""
    dyn, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.tensor([0.5, 0.3], dtype=F64), 1.0)
    T, B = 5, 3
    u_hat = torch.randn(T, B, 2, generator=torch.Generator().manual_seed(8), dtype=F64)
    x0 = torch.randn(B, 2, generator=torch.Generator().manual_seed(9), dtype=F64)
    kw = dict(dt=0.1, horizon=T, n_rollouts=4)
    open_loop = sample_rollouts(dyn, noise, x0, proposal=u_hat, generator=torch.Generator().manual_seed(3), **kw)
    step = iter(range(T))
    feedback = sample_rollouts(dyn, noise, x0, proposal=lambda x, t: u_hat[next(step)].unsqueeze(-2).expand(B, 4, 2),
                               generator=torch.Generator().manual_seed(3), **kw)
    torch.testing.assert_close(open_loop.controls, feedback.controls, rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(open_loop.girsanov_cost, feedback.girsanov_cost, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(open_loop.final_states, feedback.final_states, rtol=1e-13, atol=1e-14)


def test_same_generator_seed_same_rollouts_and_noise_statistics():
    dyn, noise = brownian()
    kw = dict(dt=0.25, horizon=4, n_rollouts=20_000)
    a = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), generator=torch.Generator().manual_seed(9), **kw)
    b = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), generator=torch.Generator().manual_seed(9), **kw)
    assert torch.equal(a.final_states, b.final_states)
    # x_T = σ W_1: variance σ² = 0.25 per coordinate; 5 standard errors of a sample variance (√(2/K)·σ²).
    var = a.final_states.var(0)
    assert torch.all((var - 0.25).abs() < 5 * math.sqrt(2 / 20_000) * 0.25)


def test_full_noise_matrix_gives_noise_velocity_covariance_sigma_sigma_t_over_dt():
    sigma = torch.tensor([[0.5, 0.0], [0.3, 0.4]], dtype=F64)
    noise = ControlNoise(sigma, 1.0)
    assert not noise.diagonal
    dt, K = 0.1, 40_000
    r = sample_rollouts(LinearSDE.brownian(2, dtype=F64), noise, torch.zeros(2, dtype=F64), dt=dt, horizon=1, n_rollouts=K,
                        generator=torch.Generator().manual_seed(2))
    cov = torch.cov(r.controls[0].T) * dt
    # Sample covariance error ~ √(2/K)·|σσᵀ|: 5 such standard errors.
    assert torch.allclose(cov, sigma @ sigma.T, atol=5 * math.sqrt(2 / K) * 0.5)


@pytest.mark.parametrize("store_states", [False, True])
def test_time_invariant_running_cost_evaluated_once_equals_per_step_sum(store_states):
    """A cost marked ``time_invariant`` is charged on all steps' states after the loop; the total
    is the same left-point sum as one call per step (round-off only, float64)."""
    from torch_lsoc.continuous import GoalDistanceCost, PairDistanceCost, SumCost

    team = TeamDynamics.replicate(Unicycle(), 2)
    noise = ControlNoise(torch.tensor([1.0, 0.5, 1.0, 0.5], dtype=F64), 2.0)
    x0 = torch.tensor([[0.0, 0.0, 1.0, 0.5, 3.0, 1.0, 0.5, -0.2], [1.0, 2.0, 0.3, 0.0, 4.0, 4.0, 0.3, 1.0]], dtype=F64)
    q = SumCost(GoalDistanceCost(2, [0, 1], [[5.0, 5.0], [6.0, 1.0]], [0.9, 0.7], dtype=F64), PairDistanceCost(2, [[0, 1]], 1.5, dtype=F64))
    assert q.time_invariant
    kw = dict(dt=0.1, horizon=9, n_rollouts=16, proposal=torch.full((9, 4), 0.2, dtype=F64), store_states=store_states)
    once = sample_rollouts(team, noise, x0, running_cost=q, generator=torch.Generator().manual_seed(4), **kw)
    per_step = sample_rollouts(team, noise, x0, running_cost=lambda x, t: q(x, t),  # no attribute: one call per step
                               generator=torch.Generator().manual_seed(4), **kw)
    assert torch.equal(once.final_states, per_step.final_states)
    torch.testing.assert_close(once.running_cost, per_step.running_cost, rtol=1e-13, atol=1e-12)
    assert not SumCost(q, lambda x, t: x[..., 0] * t).time_invariant


@pytest.mark.parametrize("n", [INVERSE_CDF_MIN - 1, 200_001])  # below the inverse CDF's threshold, and an odd size above it
def test_standard_normal_draws_are_standard_normal_and_reproducible(n):
    z = standard_normal((n,), torch.Generator().manual_seed(5), F64, torch.device("cpu"))
    assert z.shape == (n,) and z.dtype == F64 and bool(torch.isfinite(z).all())
    assert torch.equal(z, standard_normal((n,), torch.Generator().manual_seed(5), F64, torch.device("cpu")))
    # Mean, variance and fourth moment of N(0, 1) within 5 standard errors (1/√n, √(2/n), √(96/n)).
    assert abs(z.mean().item()) < 5 / math.sqrt(n)
    assert abs(z.var().item() - 1.0) < 5 * math.sqrt(2 / n)
    assert abs(z.pow(4).mean().item() - 3.0) < 5 * math.sqrt(96 / n)
    # The normal CDF at a few points: binomial standard errors √(p(1 − p)/n).
    for c in (-2.0, -0.5, 0.0, 1.0, 2.5):
        p = 0.5 * (1 + math.erf(c / math.sqrt(2)))
        assert abs((z <= c).double().mean().item() - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_standard_normal_is_the_quantile_of_each_uniform_and_float32_is_torch_randn():
    n = 100_000
    z = standard_normal((2, n), torch.Generator().manual_seed(6), F64, torch.device("cpu"))
    u = torch.rand((2, n), generator=torch.Generator().manual_seed(6), dtype=F64)
    # One draw per uniform, the quantile of its cell's midpoint, against Python's own inverse CDF
    # (Wichura's AS 241, about 1e-16 relative): within 4 roundings, both errors included.
    def quantile(k: int) -> float:  # of the midpoint (k + ½) 2⁻⁵³, which float64 holds exactly below ½
        return NormalDist().inv_cdf((k + 0.5) * 2.0**-53) if k < 2**52 else -quantile(2**53 - 1 - k)

    # The generator's uniforms u = k 2⁻⁵³, centred exactly: 2u − 1 + 2⁻⁵³ = (2k + 1 − 2⁵³) 2⁻⁵³.
    assert torch.equal(centred_uniforms((2, n), torch.Generator().manual_seed(6)), u * 2.0 - (1.0 - 2.0**-53))
    for k in (0, 1, 7, 2**52 - 1, 2**52, 2**53 - 2, 2**53 - 1):  # the extreme cells and those at 1/2
        exact = quantile(k)
        assert abs(normal_quantile_(torch.tensor([(2 * k + 1 - 2**53) * 2.0**-53], dtype=F64)).item() - exact) <= 4 * EPS * abs(exact)
    sample = torch.tensor([quantile(int(k)) for k in (u.flatten()[:5000] * 2.0**53).tolist()], dtype=F64)
    assert bool(((z.flatten()[:5000] - sample).abs() <= 4 * EPS * sample.abs()).all())
    # Consecutive draws come from consecutive uniforms: uncorrelated, and so are their squares.
    flat = z.flatten()
    for a, b in ((flat[:-1], flat[1:]), (flat[:-1] ** 2, flat[1:] ** 2)):
        assert abs(torch.corrcoef(torch.stack((a, b)))[0, 1].item()) < 5 / math.sqrt(2 * n)
    f32 = standard_normal((3, 5000), torch.Generator().manual_seed(7), torch.float32, torch.device("cpu"))
    assert torch.equal(f32, torch.randn((3, 5000), generator=torch.Generator().manual_seed(7), dtype=torch.float32))


def test_draws_and_rollouts_are_their_own_after_another_call():
    # The uniforms and the closed form's temporaries are kept buffers, and the controls take the
    # draws' memory: nothing returned may be overwritten by the next call.
    gen = torch.Generator().manual_seed(8)
    z = standard_normal((20, 512, 6), gen, F64, torch.device("cpu"))
    z_kept = z.clone()
    standard_normal((20, 512, 6), gen, F64, torch.device("cpu"))
    assert torch.equal(z, z_kept)
    team, noise = TeamDynamics.replicate(Unicycle(), 3), ControlNoise(torch.tensor([1.0, 0.5] * 3, dtype=F64), 5.0)
    start, plan = torch.zeros(12, dtype=F64), torch.full((20, 6), 0.1, dtype=F64)
    first = sample_rollouts(team, noise, start, dt=0.1, horizon=20, n_rollouts=512, proposal=plan, generator=gen, store_states=True)
    kept = [t.clone() for t in (first.final_states, first.controls, first.states, first.girsanov_cost)]
    sample_rollouts(team, noise, start, dt=0.1, horizon=20, n_rollouts=512, proposal=plan, generator=gen, store_states=True)
    assert all(torch.equal(a, b) for a, b in zip((first.final_states, first.controls, first.states, first.girsanov_cost), kept, strict=True))


def test_a_proposal_that_requires_grad_gets_the_girsanov_terms_gradient():
    # The controls take the draws' memory only where autograd did not save the draws for the noise term.
    dyn, noise = brownian()
    gen = torch.Generator().manual_seed(9)
    proposal = torch.full((5, 2), 0.3, dtype=F64, requires_grad=True)
    rollouts = sample_rollouts(dyn, noise, torch.zeros(2, dtype=F64), dt=0.1, horizon=5, n_rollouts=4096, proposal=proposal, generator=gen)
    (grad,) = torch.autograd.grad(rollouts.girsanov_cost.sum(), proposal)
    # d/dû of Σ_k [Σ_t ½ ûᵀRû dt + √dt Σ_t (Rσ ... )ᵀz]: R û dt per rollout, plus √dt Rσ Σ_k z_{k,t}.
    z = (rollouts.controls - proposal.detach().unsqueeze(1)) * math.sqrt(0.1) / noise.sigma_diagonal
    expected = 4096 * proposal.detach() @ noise.control_weight * 0.1 + math.sqrt(0.1) * z.sum(1) @ noise.weight_sigma.T
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-9)


def _statistic(sigma, proposal):
    """A rollout statistic with every draw in it: the mean squared final state plus the mean Girsanov cost."""
    dyn = LinearSDE(torch.zeros(2, 2, dtype=F64), torch.eye(2, dtype=F64))
    r = sample_rollouts(dyn, ControlNoise(sigma, 1.0), torch.zeros(2, dtype=F64), dt=0.1, horizon=10, n_rollouts=4096,
                        proposal=proposal, generator=torch.Generator().manual_seed(0))
    return r.final_states.square().mean() + r.girsanov_cost.mean()


@pytest.mark.parametrize("proposal", [None, torch.full((10, 2), 0.3, dtype=F64)], ids=["passive", "open loop"])
def test_a_noise_that_requires_grad_gets_its_gradient(proposal):
    # The controls take the draws' memory only where no autograd tracks an operand: against central
    # differences on the same draws (a smooth statistic: error about eps² ~ 1e-10 of it).
    sigma = torch.tensor([0.7, 1.3], dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(_statistic(sigma, proposal), sigma)
    eps = 1e-5
    for c in range(2):
        step = torch.zeros(2, dtype=F64)
        step[c] = eps
        fd = (_statistic(sigma.detach() + step, proposal) - _statistic(sigma.detach() - step, proposal)) / (2 * eps)
        torch.testing.assert_close(grad[c], fd, rtol=1e-7, atol=1e-9)


# torch.func's first use scripts a helper with torch.jit.script, which warns that it is deprecated.
@pytest.mark.filterwarnings("ignore:.*torch.jit.script.*:DeprecationWarning")
def test_forward_mode_through_an_open_loop_proposal_is_its_directional_derivative():
    # The controls must not take the draws' memory under forward mode, and the kept buffers made
    # outside the transform (by the central differences, first) must not be written inside it.
    sigma, proposal = torch.tensor([0.7, 1.3], dtype=F64), torch.full((10, 2), 0.3, dtype=F64)
    direction = torch.ones_like(proposal)
    eps = 1e-5
    fd = (_statistic(sigma, proposal + eps * direction) - _statistic(sigma, proposal - eps * direction)) / (2 * eps)
    _, jvp = torch.func.jvp(lambda p: _statistic(sigma, p), (proposal,), (direction,))
    torch.testing.assert_close(jvp, fd, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("steps", [1, 4])
def test_an_open_loop_proposal_of_another_number_of_steps_is_refused(steps):
    # One step would broadcast over the horizon while its Girsanov term ½ûᵀRû dt counted once.
    dyn, noise = brownian()
    with pytest.raises(ValueError, match=rf"an open-loop proposal must have horizon = 5 steps, got shape \({steps}, 3, 2\)"):
        sample_rollouts(dyn, noise, torch.zeros(3, 2, dtype=F64), dt=0.1, horizon=5, n_rollouts=4,
                        proposal=torch.full((steps, 3, 2), 2.0, dtype=F64))
