"""The time discretisation of the path losses: trapezoid quadrature and substepped training paths
against the left-point rule, on the exact value of a linear-quadratic problem with drift."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticCost
from torch_lsoc.continuous.learned import TrainingConfig, TrainingPaths, path_loss, sample_training_paths, step_terms

F64 = torch.float64


class RiccatiValue:
    """``V = ½xᵀP(t)x + c(t)`` of ``dx = Ax dt + B(u dt + σ dw)``, ``q = ½xᵀx``, ``h = ½xᵀQ_f x``
    (scipy at 1e-12), with the interface the losses call (a stand-in for a trained network)."""

    A = np.array([[0.0, 1.0], [-1.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    Qf = 5 * np.eye(2)
    sigma, lam, t_final = 1.0, 1.0, 2.0
    n_tasks, nx, n_params = 1, 2, 0

    def __init__(self):
        A, B, S = self.A, self.B, self.B @ self.B.T * self.sigma**2 / self.lam
        cov = self.sigma**2 * B @ B.T

        def rhs(t, y):
            P = y[:4].reshape(2, 2)
            return np.concatenate([(-(A.T @ P + P @ A - P @ S @ P + np.eye(2))).ravel(), [-0.5 * np.trace(cov @ P)]])

        self.solution = solve_ivp(rhs, [self.t_final, 0.0], np.concatenate([self.Qf.ravel(), [0.0]]), rtol=1e-12, atol=1e-12,
                                  dense_output=True)
        self.value_scale = torch.ones((), dtype=F64)
        self.dynamics = LinearSDE(torch.tensor(A), torch.tensor(B))
        self.noise = ControlNoise(torch.tensor([self.sigma], dtype=F64), self.lam)
        self.running = QuadraticCost(torch.eye(2, dtype=F64))

    def _pc(self, t):
        y = torch.as_tensor(self.solution.sol(np.atleast_1d(np.asarray(t, dtype=float)).ravel()), dtype=F64)  # (5, T)
        return y[:4].T.reshape(-1, 2, 2), y[4]

    def final_value(self, x, params=None):
        return 0.5 * ((x @ torch.tensor(self.Qf)) * x).sum(-1).unsqueeze(0)

    def value_and_grad_unchecked(self, x, t, params=None, grad=True, heads=None):  # one task: heads chooses nothing
        """``x (T, B, 2)`` with ``t (T, 1)``, or ``x (B, 2)`` with a scalar ``t``."""
        P, c = self._pc(t)
        if x.ndim == 2:
            P, c = P[0], c[0]
        else:
            P, c = P.unsqueeze(1), c.unsqueeze(1)
        px = (x.unsqueeze(-2) @ P).squeeze(-2)
        return (0.5 * (px * x).sum(-1) + c).unsqueeze(0), px.unsqueeze(0)


@pytest.fixture(scope="module")
def riccati():
    return RiccatiValue()


def start_residual(riccati, quadrature, substeps, dt=0.05, n_paths=40_000):
    """``E[R_0] / V(x_0, 0)`` from one start under the optimal control, and its standard error."""
    g = torch.Generator().manual_seed(3)
    x0 = torch.tensor([[1.0, -0.5]], dtype=F64).expand(n_paths, 2)
    paths = sample_training_paths(riccati, riccati.dynamics, riccati.noise, x0, torch.zeros(n_paths, dtype=torch.long), dt=dt,
                                  n_steps=round(riccati.t_final / dt), params=None, follows=torch.zeros(n_paths, dtype=torch.long),
                                  exploration=torch.zeros(1, dtype=F64), correlation=0.0, generator=g, substeps=substeps)
    value, increments, final = step_terms(riccati, riccati.dynamics, riccati.noise, riccati.running, paths, quadrature)
    residual = final[0] + increments[0].sum(0) - value[0, 0]
    v0 = value[0, 0, 0].item()
    return residual.mean().item() / v0, residual.std().item() / math.sqrt(n_paths) / abs(v0)


def test_the_trapezoid_on_substeps_removes_the_first_order_bias_of_the_left_point(riccati):
    """The truth's mean residual is the bias the losses would learn as an error of ``V``. Measured
    here at dt = 0.05: +6.5 % of ``V(x_0)`` with the left point, +2.3 % with the trapezoid alone,
    −0.07 % with the trapezoid on 10 substeps (sampling error ≈ 0.09 % of ``V``)."""
    left, se_left = start_residual(riccati, "left", 1)
    best, se_best = start_residual(riccati, "trapezoid", 10)
    assert abs(left) > 0.02 + 5 * se_left
    assert abs(best) < 0.005 + 5 * se_best
    assert abs(best) < abs(left) / 5


def test_the_trapezoid_increment_is_the_mean_of_both_ends_under_the_steps_control(riccati):
    """On a hand-made path, against the formula: ``a_n = ½[g(x_n, u_n) + g(x_{n+1}, u_n)] dt − ∇V_nᵀBσ Δw_n``
    with ``g = q − ½‖σᵀBᵀ∇V‖²/λ − ∇VᵀBu``; before a path's start step the increment is zero."""
    g = torch.Generator().manual_seed(0)
    N, B, dt = 4, 3, 0.5
    states, controls, z = (torch.randn(shape, generator=g, dtype=F64) for shape in ((N + 1, B, 2), (N, B, 1), (N, B, 1)))
    times = torch.arange(N + 1, dtype=F64) * dt
    start = torch.tensor([0, 1, 3])
    paths = TrainingPaths(states, controls, z, times, start, None, torch.zeros(B, dtype=torch.long))
    value, increments, final = step_terms(riccati, riccati.dynamics, riccati.noise, riccati.running, paths, "trapezoid")
    b = torch.tensor(riccati.B)
    expected = torch.zeros(N, B, dtype=F64)
    for n in range(N):
        ends = []
        for m in (n, n + 1):
            _, grad = riccati.value_and_grad_unchecked(states[m], times[m].item())
            btg = grad[0] @ b
            ends.append(0.5 * states[m].pow(2).sum(-1) - 0.5 * btg.pow(2).sum(-1) - (btg * controls[n]).sum(-1))
            if m == n:
                noise_part = (btg * z[n]).sum(-1) * math.sqrt(dt)
        expected[n] = torch.where(n >= start, 0.5 * (ends[0] + ends[1]) * dt - noise_part, 0.0)
    assert torch.allclose(increments[0], expected, rtol=1e-12, atol=1e-12)
    assert torch.allclose(value[0], torch.stack([riccati.value_and_grad_unchecked(states[n], times[n].item())[0][0] for n in range(N)]),
                          rtol=1e-12, atol=0)
    assert torch.allclose(final, riccati.final_value(states[-1]), rtol=1e-12, atol=0)


def test_one_substep_is_the_plain_euler_path_and_substeps_sum_their_noise(riccati):
    """``substeps = 1`` draws the same stream as before; with ``k`` substeps the recorded increment
    is the normalised sum of the substeps' and the path is the Euler chain on ``dt/k``."""
    x0 = torch.tensor([[0.5, 0.2], [-1.0, 0.3]], dtype=F64)
    kwargs = dict(dt=0.1, n_steps=3, params=None, follows=torch.zeros(2, dtype=torch.long), exploration=torch.zeros(1, dtype=F64),
                  correlation=0.0, controlled=False)
    start = torch.zeros(2, dtype=torch.long)
    one = sample_training_paths(None, riccati.dynamics, riccati.noise, x0, start, generator=torch.Generator().manual_seed(1), **kwargs)
    fine = torch.randn((3, 2, 1), generator=torch.Generator().manual_seed(1), dtype=F64)
    assert torch.equal(one.noise, fine)
    k = 4
    many = sample_training_paths(None, riccati.dynamics, riccati.noise, x0, start, generator=torch.Generator().manual_seed(1),
                                 substeps=k, **kwargs)
    fine = torch.randn((3, k, 2, 1), generator=torch.Generator().manual_seed(1), dtype=F64)
    assert torch.allclose(many.noise, fine.sum(1) / math.sqrt(k), rtol=1e-14, atol=1e-15)
    a, b, h = torch.tensor(riccati.A), torch.tensor(riccati.B), 0.1 / k
    x = x0
    for n in range(3):
        for j in range(k):
            x = x + x @ a.T * h + riccati.sigma * math.sqrt(h) * fine[n, j] @ b.T
        assert torch.allclose(many.states[n + 1], x, rtol=1e-13, atol=1e-14)


def test_the_configuration_checks_quadrature_and_substeps():
    with pytest.raises(ValueError, match="quadrature"):
        TrainingConfig(quadrature="simpson")
    with pytest.raises(ValueError, match="substeps"):
        TrainingConfig(substeps=0)


def truth_path_loss(riccati, dt, ito_correction, n_paths=4000):
    """The path loss of the exact value on optimally controlled paths from ``x0 ~ N(0, I)`` at ``t = 0``,
    simulated on substeps of 0.005: what is left is the discretisation's noise, the floor under any network's loss."""
    g = torch.Generator().manual_seed(4)
    x0 = torch.randn(n_paths, 2, generator=g, dtype=F64)
    paths = sample_training_paths(riccati, riccati.dynamics, riccati.noise, x0, torch.zeros(n_paths, dtype=torch.long), dt=dt,
                                  n_steps=round(riccati.t_final / dt), params=None, follows=torch.zeros(n_paths, dtype=torch.long),
                                  exploration=torch.zeros(1, dtype=F64), correlation=0.0, generator=g, substeps=round(dt / 0.005))
    value, increments, final = step_terms(riccati, riccati.dynamics, riccati.noise, riccati.running, paths, "trapezoid",
                                          ito_correction=ito_correction)
    return path_loss("path", value, increments, final, paths.active, riccati.value_scale)[0].item()


def test_with_the_ito_correction_the_noise_floor_falls_as_dt_squared(riccati):
    """With the correction, the truth's residual is noise of order dt^1.5 a step, so the loss floor falls
    as dt² (measured 3.6e-3 → 8.9e-4 from dt = 0.05 to 0.025, ×4.1); without it, the Itô remainder
    (order dt a step) leaves a floor that falls as dt only (measured ×2.0) and is 28× higher at dt = 0.05.
    Sampling error of each floor: about 3 % (4000 paths)."""
    coarse, fine = truth_path_loss(riccati, 0.05, True), truth_path_loss(riccati, 0.025, True)
    plain_coarse, plain_fine = truth_path_loss(riccati, 0.05, False), truth_path_loss(riccati, 0.025, False)
    assert 3.2 < coarse / fine < 5.0
    assert 1.6 < plain_coarse / plain_fine < 2.6
    assert plain_coarse > 15 * coarse
