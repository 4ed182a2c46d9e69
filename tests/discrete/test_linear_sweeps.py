"""Sweeps carried in linear space: the same iterates as log-space sweeps, and back to log space
once the values spread past the trusted range."""

import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, PassiveFactor, solve
from torch_lsoc.discrete._fixed_point import FixedPointRun
from torch_lsoc.discrete._problem import make_problem
from torch_lsoc.discrete._start import warm_start

from .oracles import PAPER_COMPONENTS, direct_log_z, paper_team, random_problem, random_stochastic


def paper_problem(dtype):
    team = paper_team(dtype)
    sub = team.subsystems[2]
    h = torch.stack([team.final_cost(2, c, 100.0) for c in PAPER_COMPONENTS])
    return sub.passive, sub.q, sub.boundary, h


def runs_from_above(P, q, boundary, h):
    """Two runs of the same problem from ``"above"``: one sweeping in linear space, one in log space."""
    problem = make_problem(P, q, boundary, h)
    start, may_fall = warm_start(problem, "above", allow_unreachable=False)
    linear, log_space = (FixedPointRun(problem, False, start.clone(), may_fall) for _ in range(2))
    assert linear.linear is not None
    log_space.linear = None
    return linear, log_space


def relative(a, b):
    return float(((a - b).abs() / (1 + b.abs())).max())


@pytest.mark.parametrize("case", ["paper", "random", "gathered"])
def test_each_iterate_is_the_log_space_sweeps_to_within_rounding(case):
    if case == "paper":  # grid stencils, values 600 nats apart on the boundary, q up to 1.25e5
        P, q, boundary, h = paper_problem(torch.float64)
    elif case == "random":  # dense factors
        factors, q, boundary, h = random_problem((4, 3, 5), n_tasks=3, seed=4)
        P = KroneckerPassive(factors)
    else:  # a factor of more than 128 states: its products are gathered sums
        g = torch.Generator().manual_seed(1)
        factors = [PassiveFactor(random_stochastic(150, density=0.05, generator=g)), PassiveFactor(random_stochastic(3, generator=g))]
        _, q, boundary, h = random_problem((150, 3), n_tasks=2, seed=5)
        P = KroneckerPassive(factors)
    linear, log_space = runs_from_above(P, q, boundary, h)
    for sweep in range(12):
        linear.step(), log_space.step()
        assert linear.linear is not None, sweep  # still in linear space: nothing here spreads that far
        # Each sweep rounds differently (a product of e^{-q/λ} S against exp(log S - q/λ)): a few
        # roundings of the log per sweep, relative to 1 + |log_z|, accumulated over 12 sweeps.
        assert relative(linear.log_z, log_space.log_z) < 1e-14, sweep
    # The boundary is set as the log-space sweep sets it, to the bit.
    flat = linear.log_z.reshape(linear.log_z.shape[0], -1)
    assert torch.equal(flat[:, linear.problem.boundary_index], linear.problem.boundary_log_z)


def skipping_problem(dtype, q_skip: float):
    """5 states, exit at 0: 1 → 0 at cost ``q_skip``, 2 → 1 or 3 (half each), 3 → 4 → 0 at cost 60 each.
    State 2's value comes through state 1, so state 1's linear iterate ``e^{-q/λ} S`` must keep it."""
    P = torch.zeros(5, 5, dtype=dtype)
    P[0, 0] = P[1, 0] = P[3, 4] = P[4, 0] = 1.0
    P[2, 1] = P[2, 3] = 0.5
    q = torch.tensor([0.0, q_skip, 1.0, 60.0, 60.0], dtype=dtype)
    return P, q, torch.arange(5) == 0, torch.zeros(1, 5, dtype=dtype)


def test_float32_sweeps_in_log_space_where_its_weights_would_underflow():
    # float32's shift sits 80 below the max, so S reaches e^80 while e^{-110} is 0 in float32: a
    # linear iterate would put state 1 at the floor and state 2 10 nats too low.
    problem = make_problem(*skipping_problem(torch.float32, 110.0))
    start, may_fall = warm_start(problem, "above", allow_unreachable=False)
    assert FixedPointRun(problem, False, start, may_fall).linear is None
    sol = solve(*skipping_problem(torch.float32, 110.0))  # init="auto": "above" here (every q >= 1)
    exact = direct_log_z(*skipping_problem(torch.float64, 110.0))
    assert sol.converged
    # float32's tolerance is 1e-5 relative to 1 + |log_z|, |log_z| <= 121 here.
    torch.testing.assert_close(sol.log_z.double(), exact, rtol=0, atol=2e-3)


@pytest.mark.parametrize("q_skip", [110.0, 720.0, 800.0])
def test_float64_weights_that_underflow_lose_nothing(q_skip):
    # e^{-720} is subnormal and e^{-800} is 0 in float64; with S <= 1 the true product is then below
    # the floor, which only raises it (by at most e^-650, as the joint path's floor).
    P, q, boundary, h = skipping_problem(torch.float64, q_skip)
    linear, log_space = runs_from_above(P, q, boundary, h)
    for _ in range(6):
        linear.step(), log_space.step()
    assert linear.linear is not None
    assert relative(linear.log_z, log_space.log_z) < 1e-14
    if q_skip < 700:  # the dense direct solve's Z is still a normal number
        torch.testing.assert_close(linear.log_z, direct_log_z(P, q, boundary, h), rtol=0, atol=1e-12)


def test_a_spread_past_the_trusted_range_goes_back_to_log_space_and_converges():
    # A walk on a chain of 27 states, exit at the left end, q = 25 per step: from "above" (0) the
    # far states fall by about 25 a sweep, and after about 22 sweeps lie more than 550 below the
    # exit, where the linear sums are no longer trusted. The solution ends near -674.
    n = 27
    ones = torch.full((n - 1,), 0.4, dtype=torch.float64)
    P = 0.2 * torch.eye(n, dtype=torch.float64) + torch.diag(ones, 1) + torch.diag(ones, -1)
    P[0, 0] += 0.4
    P[-1, -1] += 0.4  # reflecting ends
    q = torch.full((n,), 25.0, dtype=torch.float64)
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[0] = True
    h = torch.zeros(1, n, dtype=torch.float64)
    problem = make_problem(P, q, boundary, h)
    start, may_fall = warm_start(problem, "above", allow_unreachable=False)
    run = FixedPointRun(problem, False, start, may_fall)
    linear_sweeps = 0
    for _ in range(40):
        run.step()
        linear_sweeps += run.linear is not None
    assert 15 < linear_sweeps < 30  # used, then dropped
    assert float(run.log_z.amin()) < -550
    exact = direct_log_z(P, q, boundary, h)
    assert float(exact.amin()) < -600
    sol = solve(P, q, boundary, h, init="above")
    assert sol.converged
    # tol 1e-12 relative to 1 + |log_z|, |log_z| <= 674: 1e-9 absolute bounds it.
    torch.testing.assert_close(sol.log_z, exact, rtol=0, atol=1e-9)


def test_a_start_with_minus_inf_states_sweeps_in_log_space():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=6)
    problem = make_problem(KroneckerPassive(factors), q, boundary, h)
    run = FixedPointRun(problem, False)  # from -inf: zeros in linear space would hide the unreached states
    assert run.linear is None
    start = torch.zeros_like(problem.log_z_boundary)
    start.flatten(1)[:, int(problem.interior.reshape(-1).nonzero()[0])] = -math.inf  # one interior state
    start, may_fall = warm_start(problem, start, allow_unreachable=False)
    assert FixedPointRun(problem, False, start, may_fall).linear is None
