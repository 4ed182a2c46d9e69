"""The fixed point from -inf: monotone, as the paper's Z-iteration (each sweep can only raise log Z),
and its limit the dense direct solve's; its stopping rule: no stagnation while states turn finite,
no convergence claimed beyond the tolerance in float32."""

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, solve

from .oracles import direct_log_z, random_problem, random_stochastic, reflecting_walk


def test_each_sweep_from_minus_inf_raises_log_z_towards_the_direct_solve():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=6)
    passive = KroneckerPassive(factors)
    previous = None
    for sweeps in range(1, 8):
        log_z = solve(passive, q, boundary, h, method="fixed_point", max_iter=sweeps, init=None).log_z
        if previous is not None:
            finite = torch.isfinite(previous)
            assert bool((log_z[finite] >= previous[finite] - 1e-12).all()), sweeps  # monotone up to round-off
            assert bool(torch.isfinite(log_z)[finite].all())  # a state once reached stays reached
        previous = log_z
    exact = direct_log_z(passive.dense(), q, boundary, h)
    converged = solve(passive, q, boundary, h, method="fixed_point", init=None).log_z
    assert bool((previous <= exact + 1e-12).all())  # from below
    torch.testing.assert_close(converged, exact, rtol=1e-10, atol=1e-10)


def _chain(n):
    """A walk on n states (stay 1/2, left or right 1/4, reflecting), exit at state 0, q = 1."""
    return reflecting_walk(n), torch.ones(n, dtype=torch.float64), torch.arange(n) == 0, torch.zeros(1, n, dtype=torch.float64)


@pytest.mark.parametrize("method", ["fixed_point", "auto"])
def test_a_path_to_the_exit_longer_than_the_stagnation_window_converges_from_minus_inf(method):
    # 39 sweeps turn states finite (change inf); they counted as stagnation, which stopped the run
    # after 20 sweeps, unconverged.
    P, q, boundary, h = _chain(40)
    sol = solve(P, q, boundary, h, init=None, method=method)
    assert sol.converged
    # tol 1e-12 relative to 1 + |log_z|, |log_z| < 60: 1e-10 absolute bounds it.
    torch.testing.assert_close(sol.log_z, direct_log_z(P, q, boundary, h), rtol=0, atol=1e-10)


def _slow_or_far(seed, kind):
    """5 states, 4 tasks, q ~ U(0, 0.01): ``slow`` with λ = 100 (the fixed point contracts at about
    1 - 1e-4 per sweep), ``far`` with λ = 1 and exits 1 to 400 (a start 1e5 below the solution)."""
    g = torch.Generator().manual_seed(seed)
    P = random_stochastic(5, density=0.3 if kind == "slow" else 0.5, generator=g)
    q = torch.rand(5, generator=g, dtype=torch.float64) * 0.01
    if kind == "slow":
        boundary = torch.zeros(5, dtype=torch.bool)
        boundary[int(torch.randint(5, (1,), generator=g))] = True
        return P, q, boundary, torch.rand(4, 5, generator=g, dtype=torch.float64) * 50, 100.0
    boundary = torch.rand(5, generator=g) < 0.4
    boundary[0] = True
    return P, q, boundary, 1 + torch.rand(4, 5, generator=g, dtype=torch.float64) * 399, 1.0


@pytest.mark.parametrize("kind,seeds", [("slow", [7, 11, 16, 31, 41, 47]), ("far", [1, 2])])
def test_float32_reports_converged_only_within_its_tolerance(kind, seeds):
    # slow: the float32 change stopped at exactly 0 (an estimate of 0) or at a constant 6.7e-6 while
    # 1e-4 to 6e-4 off; far: the first ratio after a start 1e5 below (0.93 / 3415) made a rate of
    # 3e-4 that stopped the run after 3 sweeps, 8e-4 off. Each seed here was reported converged then.
    for seed in seeds:
        P, q, boundary, h, lam = _slow_or_far(seed, kind)
        exact = direct_log_z(P, q, boundary, h, lam)
        init = "above" if kind == "slow" else (exact - 1e5).float()
        sol = solve(P.float(), q.float(), boundary, h.float(), lam, init=init, method="fixed_point")
        error = float(((sol.log_z.double() - exact).abs() / (1 + exact.abs())).max())
        # float32's tolerance 1e-5 plus the rounding of its inputs and of 5 sweeps' worth of it.
        assert not sol.converged or error < 5e-5, (seed, error)
