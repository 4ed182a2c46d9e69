"""The fixed point from -inf: monotone, as the paper's Z-iteration (each sweep can only raise log Z),
and its limit the dense direct solve's."""

import math
import shutil

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, solve
from torch_lsoc.discrete._fixed_point import relative_change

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


needs_compiler = pytest.mark.skipif(not (shutil.which("c++") or shutil.which("g++")), reason="torch.compile needs a C++ compiler on CPU")


@needs_compiler
def test_the_compiled_change_is_the_eager_one_with_every_kind_of_state():
    g = torch.Generator().manual_seed(1)
    old = torch.randn(3, 4, 6, generator=g, dtype=torch.float64) * 10
    new = old + torch.randn(3, 4, 6, generator=g, dtype=torch.float64)
    old[2], new[2] = -math.inf, -math.inf  # stays -inf: no change
    old[1, 3, 5] = -math.inf  # turned finite: an infinite change
    new[0, 0, 0] = -math.inf  # fell to -inf: a change only where the run says states may fall
    for may_fall in (True, False):
        eager = relative_change(new, old, may_fall=may_fall)
        torch.testing.assert_close(relative_change(new, old, may_fall=may_fall, compiled=True), eager, rtol=0, atol=0)
    assert relative_change(new, old, compiled=True)[0] == math.inf


@needs_compiler
def test_a_compiled_solve_is_the_eager_solve():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=6)
    passive = KroneckerPassive(factors)
    eager, compiled = solve(passive, q, boundary, h), solve(passive, q, boundary, h, compile=True)
    assert compiled.iterations == eager.iterations and compiled.converged
    torch.testing.assert_close(compiled.log_z, eager.log_z, rtol=0, atol=0)
    torch.testing.assert_close(compiled.log_z, direct_log_z(passive.dense(), q, boundary, h), rtol=1e-10, atol=1e-10)
    with pytest.raises(TypeError, match="compile must be True or False"):
        solve(passive, q, boundary, h, compile="yes")
