"""The fixed point from -inf: monotone, as the paper's Z-iteration (each sweep can only raise log Z),
and its limit the dense direct solve's."""

import torch

from torch_lsoc.discrete import KroneckerPassive, solve

from .oracles import direct_log_z, random_problem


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
