"""The default solve's converged flag on random small problems: within tol of a direct solve.

The fixed point's estimate ``Δ ρ̂/(1-ρ̂)`` is an estimate, not a bound; ``auto`` hands a slowly
mixing fixed point to Newton–Krylov, whose estimate has the dtype's round-off floor. Here, on
problems of both kinds (random sparse chains and lazy walks between two exits, some with q = 0
almost everywhere), every solve that says it converged is within its tol of the direct solve.
"""

import pytest
import torch

from torch_lsoc.discrete import solve

from .oracles import direct_log_z

F64 = torch.float64


def random_chain(g, n):
    """Up to 4 random successors per state plus a path through all of them (so every state can exit)."""
    P = torch.zeros(n, n, dtype=F64)
    for i in range(n):
        k = int(torch.randint(1, 5, (1,), generator=g))
        P[i, torch.randperm(n, generator=g)[:k]] = torch.rand(k, generator=g, dtype=F64) + 0.05
        P[i, min(i + 1, n - 1)] += 0.05
    boundary = torch.rand(n, generator=g) < 0.12
    boundary[-1] = True
    return P / P.sum(1, keepdim=True), boundary


def lazy_walk(g, n):
    """Stay with a random probability, else one step left or right; exits at both ends (slow mixing)."""
    stay = float(torch.rand(1, generator=g)) * 0.9
    P = torch.zeros(n, n, dtype=F64)
    for i in range(n):
        P[i, i] += stay
        P[i, max(i - 1, 0)] += (1 - stay) / 2
        P[i, min(i + 1, n - 1)] += (1 - stay) / 2
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[0] = boundary[-1] = True
    return P, boundary


def cases(count):
    g = torch.Generator().manual_seed(11)
    for i in range(count):
        n = int(torch.randint(8, 50, (1,), generator=g))
        P, boundary = (lazy_walk if i % 3 == 0 else random_chain)(g, n)
        q = torch.rand(n, generator=g, dtype=F64) * [0.0, 0.01, 0.1, 1.0][i % 4]
        q[torch.rand(n, generator=g) < 0.5] *= float(i % 2)
        h = torch.rand(int(torch.randint(1, 4, (1,), generator=g)), n, generator=g, dtype=F64) * [1.0, 10.0, 50.0][i % 3]
        tol = 10 ** (-5 - 6 * float(torch.rand(1, generator=g)))
        yield P, q, boundary, h, [0.5, 1.0, 2.0][i % 3], tol, [None, "above"][(i // 2) % 2]


def test_every_converged_solve_is_within_its_tol_of_the_direct_solve():
    compared = 0
    for P, q, boundary, h, lam, tol, init in cases(150):
        sol = solve(P, q, boundary, h, lam, tol=tol, init=init)
        exact = direct_log_z(P, q, boundary, h, lam)
        # The dense solve loses digits where z lies far below a task's largest exit (e^-30 of it
        # is below its rounding): compared only where one Bellman step of it moves it by < 1e-12.
        step = -q / lam + torch.logsumexp(torch.log(P) + exact[:, None, :], dim=-1)
        step[:, boundary] = exact[:, boundary]
        if not bool(((step - exact).abs() / (1 + exact.abs()) < 1e-12).all()):
            continue
        compared += 1
        error = float(((sol.log_z - exact).abs() / (1 + sol.log_z.abs())).max())
        assert sol.converged, sol.describe()
        assert error <= tol, f"{sol.describe()}: error {error:.3g} against the direct solve"
    # The test can tell: most problems are compared (all 150 here); with the estimate Δ alone,
    # no 1/(1-ρ̂), 70 of them said converged off by more than their tol.
    assert compared >= 100


def _error(sol, exact):
    return float(((sol.log_z.double() - exact).abs() / (1 + exact.abs())).max())


def test_a_rate_read_from_changes_of_a_few_roundings_does_not_stop_the_run_early():
    # Changes of ~50 roundings alternate between ratios of 1 and (k-1)/k: three of the latter in a
    # row read 0.9878 for a true 0.9910 and stopped the run 1.25e-12 off at tol 1e-12.
    P = torch.tensor([[0.5775874249497744, 0.0, 0.4224125750502255, 0.0], [0.0, 0.825508888196492, 0.17449111180350793, 0.0],
                      [0.020586667628572433, 0.24790373382214537, 0.4080551511744097, 0.32345444737487256],
                      [0.0, 0.0, 0.49999395951983977, 0.5000060404801603]], dtype=F64)
    q = torch.tensor([0.023376861463304185, 0.0024765370998830805, 0.0007345166291724492, 0.0048018331660404315], dtype=F64)
    boundary = torch.tensor([True, False, False, False])
    h = torch.tensor([[47.297598790855275, 32.35980480267131, 4.300852450424419, 26.598159204233717]], dtype=F64)
    sol = solve(P, q, boundary, h, 1.0, method="fixed_point")
    assert sol.converged and _error(sol, direct_log_z(P, q, boundary, h, 1.0)) <= 1e-12


def test_a_slow_state_behind_a_fast_one_is_seen_before_the_run_stops():
    # A start off by 1e-3 at a fast state (policy stay 0.27 a sweep) and a slow one (0.89): the fast
    # state's change leads for two ratios of 0.27, which stopped the run 6.5× its tol off; the third
    # ratio shows the slow state's.
    P = torch.tensor([[1.0, 0.0, 0.0], [0.7, 0.3, 0.0], [0.1, 0.0, 0.9]], dtype=F64)
    q = torch.tensor([0.0, 0.1, 0.01], dtype=F64)
    boundary = torch.tensor([True, False, False])
    h = torch.zeros(1, 3, dtype=F64)
    exact = direct_log_z(P, q, boundary, h)
    init = exact - torch.tensor([0.0, 1e-3, 1e-3], dtype=F64)
    sol = solve(P, q, boundary, h, tol=1e-4, init=init, method="fixed_point")
    assert sol.converged and _error(sol, exact) <= 1e-4


def test_a_float32_rate_that_still_rises_does_not_stop_the_run_early():
    # A lazy walk on 8 states with exits at both ends, started near the solution: its trusted ratios
    # rose 0.37, 0.43, 0.49, 0.56 (heading for 0.95), and their max stopped the run 3.4× its tol off.
    n, move = 8, 0.2261163592338562
    P = torch.diag(torch.full((n - 1,), move, dtype=F64), 1) + torch.diag(torch.full((n - 1,), move, dtype=F64), -1)
    P += torch.diag(1 - P.sum(1))
    q = torch.tensor([0.006981889717280865, 0.006711842957884073, 0.007250726688653231, 0.006165561266243458,
                      0.0022600842639803886, 0.0015741751994937658, 0.0021065217442810535, 0.007971994578838348], dtype=F64)
    boundary = torch.tensor([True] + [False] * (n - 2) + [True])
    h = torch.tensor([[0.7947479486465454, 0.31350401043891907, 0.6669449210166931, 0.28421351313591003,
                       0.5743783116340637, 0.6934155225753784, 0.6493437886238098, 0.7296939492225647]], dtype=F64)
    init = torch.tensor([[-0.7947479486465454, -0.8531078100204468, -0.8853754997253418, -0.8788362145423889,
                          -0.8567752242088318, -0.8265008926391602, -0.7656610012054443, -0.7296939492225647]])
    P32, q32, h32 = P.float(), q.float(), h.float()
    tol = 2.343e-4
    sol = solve(P32, q32, boundary, h32, tol=tol, init=init, method="fixed_point")
    # The inputs are float32 numbers, so the float64 solve of them is exact to 1e-13 here.
    exact = direct_log_z(P32.double(), q32.double(), boundary, h32.double())
    assert sol.converged and _error(sol, exact) <= tol


def test_a_float32_task_near_round_off_keeps_the_rate_it_contracts_at():
    # F = 2 in float32: both tasks' changes fell below 16 roundings while still contracting at
    # 0.88 per sweep; each was then read as settled at round-off, "converged" 1.38e-5 off at tol 1e-5.
    P = torch.tensor([[0.0, 0.3953801989555359, 0.13543333113193512, 0.30582547187805176, 0.16336098313331604],
                      [0.4000001847743988, 0.10222650319337845, 0.0, 0.49777331948280334, 0.0],
                      [0.5018913745880127, 0.17130419611930847, 0.0, 0.0, 0.32680442929267883],
                      [0.0, 0.37267670035362244, 0.15442098677158356, 0.0, 0.4729023277759552],
                      [0.0, 0.0, 0.3284015655517578, 0.0, 0.6715984344482422]], dtype=torch.float32)
    q = torch.tensor([0.0016990600852295756, 0.0, 0.006133887451142073, 0.006019984371960163, 0.003813078859820962])
    boundary = torch.tensor([False, True, False, False, False])
    h = torch.tensor([[38.123966217041016, 38.90037155151367, 36.72684097290039, 33.03586196899414, 42.54435348510742],
                      [21.51593780517578, 17.0163516998291, 44.78057861328125, 4.28780460357666, 48.45559310913086]])
    exact = direct_log_z(P.double(), q.double(), boundary, h.double(), 0.5)
    for method in ("fixed_point", "auto"):
        for init in (None, "above"):
            sol = solve(P, q, boundary, h, 0.5, method=method, init=init)
            # The inputs are float32 numbers, so the float64 solve of them is exact to 1e-13 here.
            assert not sol.converged or _error(sol, exact) <= 1e-5, (method, init, sol.describe(), _error(sol, exact))


def test_float32_products_near_zero_round_as_float32_does():
    # A shift 80 below the max made every sum e^80 and its log round to ulp(80) = 7.6e-6: 36 roundings
    # of values near -0.06, and a Newton-Krylov solve "converged" 1.42e-5 off at tol 1e-5.
    from torch_lsoc.discrete import KroneckerPassive
    from torch_lsoc.discrete._operator import log_passive_apply

    g = torch.Generator().manual_seed(0)
    M = torch.rand(6, 6, generator=g, dtype=F64)
    P = (M / M.sum(1, keepdim=True)).float()
    log_v = -0.1 * torch.rand(1, 6, generator=g, dtype=F64).float()
    out = log_passive_apply(log_v, KroneckerPassive([P]))
    exact = torch.logsumexp(P.double().log() + log_v.double()[0], dim=1)
    # exp, a sum of 6 terms and log, each rounded once in float32: a few roundings of |log| < 0.1.
    assert float((out.double()[0] - exact).abs().max()) <= 4 * torch.finfo(torch.float32).eps


def test_float32_headroom_is_taken_only_by_the_task_that_needs_it():
    # Task 1 spreads 70 nats along a chain (sums at its max of e^-70 < e^-58 with finite successors),
    # so its shift moves 80 below its max; task 0, near 0, keeps its shift at the max and its
    # few roundings (a batch-wide headroom rounded it to ulp(80), 36 roundings).
    from torch_lsoc.discrete import KroneckerPassive
    from torch_lsoc.discrete._operator import Buffers, log_passive_apply

    n = 6
    g = torch.Generator().manual_seed(1)
    P = torch.zeros(n, n, dtype=F64)
    idx = torch.arange(n)
    stay = 0.3 + 0.4 * torch.rand(n, generator=g, dtype=F64)
    P[idx, idx] = stay
    P[idx[:-1], idx[:-1] + 1] = 1 - stay[:-1]
    P[-1, -1] = 1.0
    P = P.float()
    log_v = torch.stack((-0.1 * torch.rand(n, generator=g, dtype=F64), torch.tensor([0.0] + [-70.0] * (n - 1), dtype=F64))).float()
    buffers = Buffers()
    out = log_passive_apply(log_v, KroneckerPassive([P]), buffers)
    exact = torch.logsumexp(P.double().log() + log_v.double()[:, None, :], dim=-1)
    eps = torch.finfo(torch.float32).eps
    assert buffers.rounding.below_max.tolist() == [0.0, 80.0] and buffers.rounding.reach == 80.0
    # Task 0: exp, a sum of 2 terms and log, each rounded once: a few roundings of |log| < 0.1.
    assert float((out.double()[0] - exact[0]).abs().max()) <= 4 * eps
    # Task 1: its arguments near 80 and its logs round to ulp(80) = 64 eps a few times, relative to 1 + |log_z|.
    assert float(((out.double()[1] - exact[1]).abs() / (1 + exact[1].abs())).max()) <= 4 * 64 * eps
    # The same pool on another batch: the headroom was the other batch's tasks', not this one's.
    log_passive_apply(torch.zeros(3, n), KroneckerPassive([P]), buffers)
    assert buffers.rounding.below_max == 0.0 and buffers.rounding.reach == 58.0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("method", ["fixed_point", "auto", "krylov"])
def test_a_run_that_reaches_its_solution_after_one_trusted_ratio_converges(dtype, method):
    # 0 -> 1 -> exit at q = 1: the changes go 0.5, 0.33, 0 and the iterate is the solution. With
    # one trusted ratio and zeros after it, the estimate stayed inf: "unconverged" after 23 sweeps.
    P = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=dtype)
    sol = solve(P, torch.ones(3, dtype=dtype), torch.tensor([False, False, True]), torch.zeros(1, 3, dtype=dtype), method=method)
    assert sol.converged and sol.iterations <= 3, sol.describe()
    torch.testing.assert_close(sol.log_z, torch.tensor([[-2.0, -1.0, 0.0]], dtype=dtype), rtol=0, atol=0)
