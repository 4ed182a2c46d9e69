"""Adversarial checks of the sampled half: exact discrete-time oracles, gradients of whole horizons, team costs."""

import math

import pytest
import torch

from torch_lsoc._graph import AgentGraph
from torch_lsoc.continuous import (
    ControlNoise,
    DesirabilityEstimate,
    DistanceFinalCost,
    GoalDistanceCost,
    GradientDesirability,
    LinearSDE,
    PairDistanceCost,
    PathIntegralEstimator,
    QuadraticCost,
    QuadraticFinalCost,
    RecedingHorizonController,
    SumCost,
    TeamDynamics,
    effective_sample_size,
    path_cost,
    path_integral_estimate,
    subsystem_controllers,
)
from torch_lsoc.models import Unicycle, UnicycleTeam

from .oracles import F64, control_standard_error, log_z_standard_error


def step_loop(dynamics, x0, controls, t0, dt):
    """Euler–Maruyama written out, by plain differentiable tensor operations."""
    states = [x0.expand(*controls.shape[1:-1], dynamics.nx)]
    for n in range(controls.shape[0]):
        states.append(states[-1] + dt * (dynamics.drift(states[-1], t0 + n * dt) + dynamics.apply_control(states[-1], controls[n])))
    return torch.stack(states)


def test_a_trainable_linear_model_gets_gradients_over_a_horizon_too_long_for_the_closed_form():
    # (T+1)·nx = 302 states: past LINEAR_CLOSED_FORM_MAX_STATES, the step loop runs.
    g = torch.Generator().manual_seed(0)
    A0 = torch.tensor([[0.0, 1.0], [-1.0, -0.2]], dtype=F64)
    x0, controls = torch.randn(3, 2, generator=g, dtype=F64), torch.randn(150, 3, 1, generator=g, dtype=F64)
    B = torch.tensor([[0.0], [1.0]], dtype=F64)
    A = A0.clone().requires_grad_(True)
    LinearSDE(A, B).integrate(x0, controls, 0.0, 0.01)[-1].square().sum().backward()
    A_ref = A0.clone().requires_grad_(True)
    expected = torch.autograd.grad(step_loop(LinearSDE(A_ref, B), x0, controls, 0.0, 0.01)[-1].square().sum(), A_ref)[0]
    torch.testing.assert_close(A.grad, expected, rtol=1e-12, atol=1e-12)  # the same operations: rounding only


@pytest.mark.parametrize("model", ["unicycle", "unicycle_team", "mixed_team"])
def test_whole_horizons_pass_gradcheck_in_the_controls_and_the_start(model):
    dynamics = {"unicycle": Unicycle(), "unicycle_team": TeamDynamics.replicate(Unicycle(), 2),
                "mixed_team": TeamDynamics([Unicycle(), LinearSDE(torch.tensor([[0.0, 1.0], [0.0, -0.5]], dtype=F64),
                                                                  torch.tensor([[0.0], [1.0]], dtype=F64))])}[model]
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(2, dynamics.nx, generator=g, dtype=F64, requires_grad=True)
    controls = torch.randn(6, 2, dynamics.nu, generator=g, dtype=F64, requires_grad=True)
    # gradcheck compares with central differences in float64 (its default tolerances).
    assert torch.autograd.gradcheck(lambda x, u: dynamics.integrate(x, u, 0.0, 0.1), (x0, controls))
    with torch.no_grad():
        torch.testing.assert_close(dynamics.integrate(x0, controls, 0.0, 0.1), step_loop(dynamics, x0, controls, 0.0, 0.1),
                                   rtol=1e-12, atol=1e-12)  # closed forms round their sums differently


def test_a_unicycle_horizon_after_one_under_inference_mode_is_differentiable():
    x0 = torch.tensor([0.0, 0.0, 1.0, 0.3], dtype=F64)
    with torch.inference_mode():
        Unicycle().integrate(x0, torch.zeros(5, 3, 2, dtype=F64), 0.0, 0.1)
    controls = torch.zeros(5, 3, 2, dtype=F64, requires_grad=True)
    Unicycle().integrate(x0, controls, 0.0, 0.1)[-1, :, 1].sum().backward()
    # y_5 = Σ_{n<5} dt v_n sin φ_n with v_n = 1 + dt Σ_{s<n} a_s, φ_n = 0.3 + dt Σ_{s<n} ω_s: ∂y_5/∂a_s = dt² (4 − s) sin 0.3.
    expected = 0.01 * (4 - torch.arange(5, dtype=F64)) * math.sin(0.3)
    torch.testing.assert_close(controls.grad[:, 0, 0], expected, rtol=1e-14, atol=1e-16)


def euler_chain(A, B, sigma, Q, Qf, goal, lam, dt, steps):
    """The exact ``log Z_0(x) = −½xᵀWx + bᵀx + c`` of the Euler–Maruyama chain ``x' = (I + A dt) x + Bσ√dt z``
    with the left-point cost ``Σ ½xᵀQx dt + ½(x_T − g)ᵀQ_f(x_T − g)``, backwards by Gaussian integrals,
    so it has no O(dt) bias for a sampled estimate to hide in: ``(W, b, c)``."""
    n = A.shape[0]
    eye = torch.eye(n, dtype=F64)
    M, G = eye + A * dt, B @ sigma * math.sqrt(dt)
    S = G @ G.T  # covariance of one step's noise
    W, b, c = Qf / lam, Qf @ goal / lam, -0.5 * goal @ Qf @ goal / lam
    for _ in range(steps):
        # E over y ~ N(m, S) of exp(−½yᵀWy + bᵀy): det(I + SW)^{−½} exp(−½mᵀW(I + SW)⁻¹m + bᵀ(I + SW)⁻¹m + ½bᵀS(I + WS)⁻¹b).
        inv = torch.linalg.inv(eye + S @ W)
        c = c - 0.5 * torch.logdet(eye + S @ W) + 0.5 * b @ S @ torch.linalg.inv(eye + W @ S) @ b
        W, b = M.T @ W @ inv @ M + Q * dt / lam, M.T @ inv.T @ b
    return W, b, c


def euler_chain_log_z(A, B, sigma, Q, Qf, goal, lam, dt, steps, x0):
    W, b, c = euler_chain(A, B, sigma, Q, Qf, goal, lam, dt, steps)
    return -0.5 * x0 @ W @ x0 + b @ x0 + c


def euler_chain_control(A, B, sigma, Q, Qf, goal, lam, dt, steps, x0):
    """The chain's path-integral control ``σ E[z_0] / √dt`` under the weight ``exp(−S/λ)``: ``z_0`` tilted
    by ``Z_1(Mx_0 + Gz_0)`` is Gaussian with mean ``(I + GᵀW_1G)⁻¹Gᵀ(b_1 − W_1Mx_0)``."""
    W1, b1, _ = euler_chain(A, B, sigma, Q, Qf, goal, lam, dt, steps - 1)
    M, G = torch.eye(A.shape[0], dtype=F64) + A * dt, B @ sigma * math.sqrt(dt)
    return sigma @ torch.linalg.solve(torch.eye(G.shape[1], dtype=F64) + G.T @ W1 @ G, G.T @ (b1 - W1 @ M @ x0)) / math.sqrt(dt)


@pytest.mark.parametrize("proposal", ["passive", "open_loop", "feedback"])
def test_log_z_of_a_linear_quadratic_chain_is_its_exact_value_with_or_without_a_proposal(proposal):
    A = torch.tensor([[0.0, 1.0], [-0.5, -0.2]], dtype=F64)
    B = torch.tensor([[0.3, 0.0], [1.0, 0.5]], dtype=F64)
    sigma = torch.tensor([[0.9, 0.2], [0.1, 0.7]], dtype=F64)  # a full σ: R = λ(σσᵀ)⁻¹ is not diagonal
    Q, Qf, goal = torch.tensor([[1.0, 0.2], [0.2, 0.5]], dtype=F64), torch.diag(torch.tensor([2.0, 1.0], dtype=F64)), \
        torch.tensor([0.5, -0.3], dtype=F64)
    lam, dt, steps, x0 = 0.8, 0.05, 10, torch.tensor([0.7, -0.4], dtype=F64)
    estimator = PathIntegralEstimator(LinearSDE(A, B), ControlNoise(sigma, lam), QuadraticFinalCost(goal[None], matrix=Qf),
                                      horizon=steps, dt=dt, n_rollouts=100_000, running_cost=QuadraticCost(Q),
                                      generator=torch.Generator().manual_seed(5))
    u_hat = {"passive": None, "open_loop": torch.full((steps, 2), 0.4, dtype=F64), "feedback": lambda x, t: -0.5 * x}[proposal]
    rollouts = estimator.sample(x0, 0.0, proposal=u_hat)
    estimate = path_integral_estimate(rollouts, estimator.final_cost, lam)
    exact = euler_chain_log_z(A, B, sigma, Q, Qf, goal, lam, dt, steps, x0)
    # Sampling error only (the oracles are the discrete chain's): 4 delta-method standard errors (0.005 to 0.007 here).
    assert abs(estimate.log_z.item() - exact.item()) < 4 * log_z_standard_error(estimate.log_sample_weights).item()
    control = euler_chain_control(A, B, sigma, Q, Qf, goal, lam, dt, steps, x0)
    # 4 standard errors of the self-normalised mean Σ_k w_k v_k (0.04 to 0.06 per channel here).
    error = control_standard_error(estimate.log_sample_weights, rollouts.controls[0], estimate.control)
    assert ((estimate.control[0] - control).abs() < 4 * error[0]).all()


def test_with_no_costs_log_z_is_zero_and_a_proposal_only_reweights():
    estimator = PathIntegralEstimator(LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.ones(2, dtype=F64), 0.5),
                                      QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), weight=0.0), horizon=8, dt=0.1,
                                      n_rollouts=20_000, generator=torch.Generator().manual_seed(2))
    x0 = torch.zeros(3, 2, dtype=F64)
    assert torch.equal(estimator.estimate(x0).log_z, torch.zeros(1, 3, dtype=F64))
    tilted = estimator.estimate(x0, proposal=torch.full((8, 2), 0.3, dtype=F64))
    # E_û[exp(−S̃/λ)] = 1 by Girsanov: log Ẑ = 0 up to sampling error (4 standard errors).
    assert (tilted.log_z.abs() < 4 * log_z_standard_error(tilted.log_sample_weights)).all()


@pytest.mark.parametrize(("pairs", "match"), [
    ([(1, 3)], r"pairs \[\(1, 3\)\] join agents that are not neighbours"),
    ([(1, 2), (2, 1)], r"pairs \[\(1, 2\)\] are given more than once"),
])
def test_a_pair_term_no_subsystem_would_hold_or_one_given_twice_is_refused(pairs, match):
    graph = AgentGraph(3, [(1, 2), (2, 3)])  # 1 and 3 share subsystem 2, but neither is its central agent
    starts = torch.tensor([[10, 10, 0.3, 0], [10, 30, 0.3, 0], [10, 20, 0.3, 0]], dtype=F64)
    with pytest.raises(ValueError, match=match):
        UnicycleTeam.build(graph, starts, [35.0, 20.0], [[35.0, 28.0]], pairs=pairs)


def test_one_task_of_an_estimate_is_that_task_or_an_index_error():
    estimate = DesirabilityEstimate(torch.tensor([[1.0], [2.0], [3.0]], dtype=F64), torch.arange(6, dtype=F64).reshape(3, 1, 2))
    assert torch.equal(estimate.task(-1).log_z, torch.tensor([[3.0]], dtype=F64))
    assert torch.equal(estimate.task(-3).control, estimate.task(0).control)
    for f in (3, -4):
        with pytest.raises(IndexError, match=f"task {f} is out of range for an estimate of F = 3 tasks"):
            estimate.task(f)


@pytest.mark.parametrize(("feedback", "error", "match"), [
    (lambda x, t: torch.zeros(x.shape[:-1] + (2,)), TypeError, "a feedback proposal returned torch.float32 on cpu for states torch.float64"),
    (lambda x, t: 0.0, TypeError, r"a feedback proposal û\(x, t\) must return a tensor \(4, 2\), got float"),
    (lambda x, t: torch.zeros(3, dtype=F64), ValueError, r"must map \(\*B, K, nx\) to \(\*B, K, nu\) = \(4, 2\), got \(3,\)"),
    (lambda x, t: torch.zeros(4, 1, dtype=F64), ValueError, r"= \(4, 2\), got \(4, 1\)"),
    (lambda x, t: torch.zeros(5, 4, 2, dtype=F64), ValueError, r"= \(4, 2\), got \(5, 4, 2\)"),
    (lambda x, t: torch.full(x.shape, torch.nan, dtype=F64), ValueError, "log Ẑ is NaN .*or a feedback proposal, returned NaN"),
])
def test_a_feedback_proposal_of_another_dtype_or_shape_or_nan_is_named(feedback, error, match):
    estimator = PathIntegralEstimator(LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.ones(2, dtype=F64)),
                                      QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), weight=1.0), horizon=3, dt=0.1, n_rollouts=4)
    with pytest.raises(error, match=match):
        estimator.estimate(torch.zeros(2, dtype=F64), proposal=feedback)


def test_a_feedback_proposal_that_broadcasts_over_the_rollouts_is_the_same_law():
    estimator = PathIntegralEstimator(LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.ones(2, dtype=F64)),
                                      QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), weight=1.0), horizon=3, dt=0.1, n_rollouts=4,
                                      generator=torch.Generator().manual_seed(0))
    u = torch.tensor([0.3, -0.2], dtype=F64)
    shared = estimator.estimate(torch.zeros(2, dtype=F64), proposal=lambda x, t: u)
    estimator.generator.manual_seed(0)
    full = estimator.estimate(torch.zeros(2, dtype=F64), proposal=lambda x, t: u.expand(*x.shape[:-1], 2))
    assert torch.equal(shared.log_z, full.log_z) and torch.equal(shared.control, full.control)


@pytest.mark.parametrize("t", [math.nan, math.inf])
@pytest.mark.parametrize("final_time", [None, 1.0])
def test_a_time_that_is_not_finite_is_refused_by_the_estimator_and_the_controller(t, final_time):
    estimator = PathIntegralEstimator(LinearSDE.brownian(1, dtype=F64), ControlNoise(torch.ones(1, dtype=F64)),
                                      QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), weight=1.0), horizon=3, dt=0.1,
                                      n_rollouts=4, running_cost=lambda x, t: t * x[..., 0] ** 2)
    x = torch.zeros(1, dtype=F64)
    with pytest.raises(ValueError, match=f"t must be a finite time, got {t}"):
        estimator.estimate(x, t)
    with pytest.raises(ValueError, match=f"t must be a finite time, got {t}"):
        RecedingHorizonController(estimator, final_time=final_time).act(x, t)
    with pytest.raises(ValueError, match=f"final_time must be a finite time or None, got {t}"):
        RecedingHorizonController(estimator, final_time=t)


def test_distance_costs_of_no_terms_are_zero():
    x = torch.randn(5, 8, generator=torch.Generator().manual_seed(0), dtype=F64)
    assert torch.equal(GoalDistanceCost(2, [], torch.zeros(0, 2, dtype=F64), 0.9)(x), torch.zeros(5, dtype=F64))
    assert torch.equal(PairDistanceCost(2, [], 1.5, dtype=F64)(x), torch.zeros(5, dtype=F64))


@pytest.mark.parametrize(("args", "error", "match"), [
    ((torch.zeros(3, 2, 1), torch.zeros(2, 2, 1), -0.1), ValueError, "dt must be finite and positive, got -0.1"),
    ((torch.zeros(3, 2, 1), torch.zeros(2, 2, 1), 0.0), ValueError, "dt must be finite and positive, got 0.0"),
    ((torch.zeros(3, 2, 1), torch.zeros(2, 1, 1), 0.1), ValueError, r"states must be \(n\+1, \*E, nx\) for controls \(n, \*E, nu\): got \(3, 2, 1\) and \(2, 1, 1\)"),
    ((torch.zeros(3, 2, 1), torch.zeros(2, 1), 0.1), ValueError, r"got \(3, 2, 1\) and \(2, 1\)"),
])
def test_path_cost_refuses_a_step_that_is_not_positive_and_episodes_that_differ(args, error, match):
    with pytest.raises(error, match=match):
        path_cost(*args)


def test_path_cost_refuses_a_control_weight_of_another_size():
    with pytest.raises(ValueError, match=r"control_weight R must be \(nu, nu\) = \(2, 2\) for the controls, got \(3, 3\)"):
        path_cost(torch.zeros(3, 2), torch.zeros(2, 2), 0.1, control_weight=torch.eye(3))


@pytest.mark.parametrize("n_tasks", [1, 2])
def test_a_log_z_that_does_not_depend_on_the_state_has_zero_control(n_tasks):
    dynamics, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.ones(2, dtype=F64))
    x = torch.ones(3, 2, dtype=F64)
    for log_z in (lambda x, t: torch.full((n_tasks, *x.shape[:-1]), -2.0, dtype=F64),  # no graph at all
                  lambda x, t: torch.round(x).sum(-1).expand(n_tasks, *x.shape[:-1])):  # a graph with zero gradient
        estimate = GradientDesirability(log_z, dynamics, noise, n_tasks).estimate(x, 0.0)
        assert torch.equal(estimate.control, torch.zeros(n_tasks, 3, 2, dtype=F64))
        assert torch.equal(estimate.log_z, log_z(x, 0.0))


def test_a_sum_of_running_costs_of_another_state_size_is_named_by_the_estimator():
    # UnicycleTeam's running costs are SumCosts: one built for a 2-member subsystem, used on 3 members.
    q = SumCost(GoalDistanceCost(2, [0], [[0.0, 0.0]], 0.9, dtype=F64))
    h = DistanceFinalCost(torch.zeros(1, 3, 2, dtype=F64), 1.0)
    with pytest.raises(ValueError, match="running_cost acts on nx = 8 states but dynamics has nx = 12"):
        PathIntegralEstimator(TeamDynamics.replicate(Unicycle(), 3), ControlNoise(torch.ones(6, dtype=F64)), h, horizon=3,
                              dt=0.1, n_rollouts=4, running_cost=q)
    with pytest.raises(ValueError, match=r"SumCost's costs act on states of different sizes nx = \[8, 12\]"):
        SumCost(GoalDistanceCost(3, [0], [[0.0, 0.0]], 0.9, dtype=F64), q)


def test_subsystem_controllers_name_the_agents_without_a_final_cost_or_log_weights():
    graph, final = AgentGraph(3, [(1, 2), (2, 3)]), QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), weight=1.0)
    kw = dict(horizon=3, dt=0.1, n_rollouts=4)
    with pytest.raises(ValueError, match=r"final_costs has no entry for agents \[2, 3\]"):
        subsystem_controllers(graph, LinearSDE.brownian(1, dtype=F64), {}, {1: final}, [1.0], **kw)
    with pytest.raises(ValueError, match=r"log_weights has no entry for agents \[3\]"):
        subsystem_controllers(graph, LinearSDE.brownian(1, dtype=F64), {}, {1: final, 2: final, 3: final}, [1.0],
                              log_weights={1: torch.zeros(1, dtype=F64), 2: torch.zeros(1, dtype=F64)}, **kw)


def test_path_cost_refuses_controls_or_a_control_weight_of_another_dtype():
    states = torch.zeros(3, 2, dtype=F64)
    with pytest.raises(TypeError, match="dtype mismatch: states is torch.float64 but controls is torch.float32"):
        path_cost(states, torch.ones(2, 2), 0.1, control_weight=torch.eye(2, dtype=F64))
    with pytest.raises(TypeError, match="dtype mismatch: states is torch.float64 but control_weight is torch.float32"):
        path_cost(states, torch.ones(2, 2, dtype=F64), 0.1, control_weight=torch.eye(2))


def test_fractional_member_indices_are_refused_not_truncated():
    with pytest.raises(ValueError, match="members must be whole member indices"):
        GoalDistanceCost(2, [0.7], [[0.0, 0.0]], 0.9, dtype=F64)
    with pytest.raises(ValueError, match=r"pairs must be whole member indices, got \[\[0.5, 1.0\]\]"):
        PairDistanceCost(3, [[0.5, 1]], 1.5, dtype=F64)
    assert GoalDistanceCost(2, [1.0], [[0.0, 0.0]], 0.9, dtype=F64).members.tolist() == [1]  # a whole float is an index


@pytest.mark.parametrize(("dtype", "offset"), [(torch.float32, 1e-23), (torch.float32, 1e-40), (F64, 1e-170), (F64, 3.0)])
def test_the_distance_cost_gradient_is_a_unit_vector_however_close_to_the_target(dtype, offset):
    # ∇_p (d/2)‖p − p^d‖ = (d/2)(p − p^d)/‖p − p^d‖ for p ≠ p^d: here (d/2) (2, −1)/√5, whatever |p − p^d|.
    h = DistanceFinalCost(torch.zeros(1, 1, 2, dtype=dtype), 2.0)
    _, grad = h.value_and_grad(torch.tensor([offset, -offset / 2, 0.0, 0.0], dtype=dtype))
    expected = torch.tensor([2.0, -1.0, 0.0, 0.0], dtype=dtype) / math.sqrt(5.0)
    torch.testing.assert_close(grad[0], expected, rtol=2 * torch.finfo(dtype).eps, atol=0.0)  # a few roundings
    assert torch.equal(h.value_and_grad(torch.zeros(4, dtype=dtype))[1], torch.zeros(1, 4, dtype=dtype))  # on the target


def test_the_ess_of_weights_that_are_all_zero_is_zero_not_nan():
    log_weights = torch.tensor([[-torch.inf] * 3, [0.0, 0.0, -torch.inf]], dtype=F64)
    assert torch.equal(effective_sample_size(log_weights), torch.tensor([0.0, 2.0], dtype=F64))


@pytest.mark.parametrize(("x", "error", "match"), [
    (torch.ones(2), TypeError, "dtype mismatch: noise is torch.float64 but x is torch.float32"),
    (torch.ones(3, dtype=F64), ValueError, r"x must have shape \(\*B, nx\) with nx = 2, got \(3,\)"),
    (torch.ones(2, dtype=torch.long), TypeError, "x must be float32 or float64, got torch.int64"),
])
def test_gradient_desirability_refuses_states_of_another_size_or_dtype(x, error, match):
    model = GradientDesirability(lambda x, t: -(x**2).sum(-1)[None], LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.ones(2, dtype=F64)), 1)
    with pytest.raises(error, match=match):
        model.estimate(x, 0.0)
