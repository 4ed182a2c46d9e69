"""Newton–Krylov: its agreement with the dense solve is in test_solve.py (every method); here, what it must not claim."""

import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, solve
from torch_lsoc.discrete._krylov import ROUND_OFF_RESIDUAL, KrylovRun
from torch_lsoc.discrete._problem import make_problem

from .oracles import direct_log_z, random_problem, reflecting_walk


def test_krylov_step_that_gmres_did_not_solve_is_not_convergence(monkeypatch):
    # A GMRES that stagnates at once returns a zero correction with relative residual 1: the
    # step's size (0) says nothing about the error, so the solve must not claim convergence.
    monkeypatch.setattr(
        "torch_lsoc.discrete._krylov.gmres", lambda apply, b, **kwargs: (torch.zeros_like(b), 1, b.new_ones(b.shape[0]))
    )
    factors, q, boundary, h = random_problem((6, 7), seed=3, q_scale=0.02, boundary_fraction=0.05)
    sol = solve(KroneckerPassive(factors), q, boundary, h, method="krylov", max_iter=200)
    assert sol.method == "krylov" and not sol.converged and sol.error_estimate == math.inf


@pytest.mark.parametrize("n,q,lam,h", [(5, 0.01, 100.0, 50.0), (20, 0.0, 1.0, 50.0), (40, 0.0, 1.0, 50.0), (40, 0.001, 1.0, 500.0)])
def test_float32_newton_reports_no_convergence_below_its_round_off(n, q, lam, h):
    # Expected exit times of 40 to 3 100 steps amplify float32's rounding of the residual past its
    # tolerance: these runs stopped "converged" 1.5e-5 to 6.8e-5 off (tol 1e-5) with a last
    # correction of 3.5e-6 to 9e-6, one of them after 100 000 operator applications.
    P, boundary = reflecting_walk(n).float(), torch.arange(n) == 0
    qs = torch.full((n,), q, dtype=torch.float32)
    hs = torch.tensor([[h], [2 * h]], dtype=torch.float32).expand(2, n)
    sol = solve(P, qs, boundary, hs, lam, method="krylov")
    # The float32 inputs solved exactly; one exit, so log_z shifts with its cost (e^-1000 is 0 in float64).
    exact = direct_log_z(P.double(), qs.double(), boundary, torch.zeros(2, n, dtype=torch.float64), lam)
    exact = exact - hs.double() / lam
    error = float(((sol.log_z.double() - exact).abs() / (1 + exact.abs())).max())
    assert sol.method == "krylov"
    assert sol.error_estimate >= error, (sol.error_estimate, error)
    assert not sol.converged or error <= sol.tol
    assert sol.iterations < 1_000  # corrections that stop shrinking at its round-off end the run


@pytest.mark.parametrize("seed", [0, 1])
def test_the_exit_time_behind_the_round_off_floor_against_the_dense_policy(seed):
    factors, q, boundary, h = random_problem((6, 7), seed=seed, q_scale=0.5, boundary_fraction=0.1)
    q = q + 0.01  # every interior cost positive: the bound from the costs holds
    P = torch.kron(factors[0], factors[1])
    exact = direct_log_z(P, q, boundary, h).reshape(h.shape[0], -1)
    interior = ~boundary.reshape(-1)
    longest = 0.0
    for log_z in exact:  # Π(x'|x) ∝ P(x'|x) z(x'); (I - Π_II) t = 1
        policy = P * log_z.exp()
        policy = policy / policy.sum(1, keepdim=True)
        a = torch.eye(int(interior.sum()), dtype=P.dtype) - policy[interior][:, interior]
        longest = max(longest, float(torch.linalg.solve(a, torch.ones(a.shape[0], dtype=P.dtype)).max()))
    run = KrylovRun(make_problem(KroneckerPassive(factors), q, boundary, h), exact.reshape(h.shape), restart=40)
    assert run._exit_time_bound() >= longest  # V ≥ q_min E[steps] + min h holds exactly
    unit = ROUND_OFF_RESIDUAL * torch.finfo(torch.float64).eps
    # tol 0 makes it solve for t by GMRES to relative residual 0.1: within 10 % of the dense t here.
    assert abs(run.round_off(0.0, 1_000) / unit - longest) <= 0.1 * longest
    assert run.round_off(1.0, 1_000) == run._exit_time_bound() * unit  # a bound within tol: no GMRES
