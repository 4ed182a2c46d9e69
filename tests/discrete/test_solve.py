import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, solve
from torch_lsoc.discrete._solve import check_options

from .oracles import PAPER_COMPONENTS, direct_log_z, paper_team, random_problem

METHODS = ["fixed_point", "krylov", "auto"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("state_shape", [(12,), (4, 5), (4, 3, 5)])
def test_matches_dense_direct_solve(state_shape, method, device):
    factors, q, boundary, h = random_problem(state_shape, seed=len(state_shape))
    K = KroneckerPassive(factors)
    ref = direct_log_z(K.dense(), q, boundary, h, lam=0.8)
    # A single agent goes in as its (S, S) matrix; on another device, as the moved operator.
    P = (factors[0] if len(state_shape) == 1 else K) if device.type == "cpu" else K.to(device)
    sol = solve(P, q.to(device), boundary.to(device), h.to(device), lam=0.8, method=method)
    assert sol.converged and sol.log_z.shape == h.shape
    # The solver's tolerance is 1e-12 relative in log space; |log_z| < 30 here.
    torch.testing.assert_close(sol.log_z.cpu(), ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("method", METHODS)
def test_slow_mixing_matches_direct_solve(method):
    # Low state cost: the fixed point contracts at ρ ≈ 0.99 and needs hundreds of sweeps; its
    # error is ≈ Δ/(1-ρ), so convergence must be judged by the estimate, not the last change.
    factors, q, boundary, h = random_problem((6, 7), seed=3, q_scale=0.02, boundary_fraction=0.05)
    K = KroneckerPassive(factors)
    ref = direct_log_z(K.dense(), q, boundary, h)
    sol = solve(K, q, boundary, h, method=method)
    assert sol.converged
    torch.testing.assert_close(sol.log_z, ref, rtol=0, atol=1e-10)


def test_coin_toss():
    # One interior state, a fair coin to two boundary states with h(H)=1, h(T)=0 (docs/math.md §2).
    P = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    boundary = torch.tensor([False, True, True])
    h = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    sol = solve(P, torch.zeros(3, dtype=torch.float64), boundary, h)
    z = sol.log_z[0].exp()
    u_heads = 0.5 * z[1] / (0.5 * z[1] + 0.5 * z[2])
    assert u_heads.item() == pytest.approx(math.exp(-1) / (math.exp(-1) + 1), abs=1e-15)
    assert round(u_heads.item(), 4) == 0.2689


def test_batched_equals_per_task():
    factors, q, boundary, h = random_problem((4, 3, 5), n_tasks=4, seed=7)
    K = KroneckerPassive(factors)
    batched = solve(K, q, boundary, h).log_z
    single = torch.cat([solve(K, q, boundary, h[f]).log_z for f in range(4)])
    # Each task stops on its own error estimate when alone: agreement to the tolerance.
    torch.testing.assert_close(batched, single, rtol=0, atol=1e-10)


def test_float32_on_paper_cost_scale():
    team64, team32 = paper_team(torch.float64), paper_team(torch.float32)
    sub64, sub32 = team64.subsystems[2], team32.subsystems[2]
    assert sub64.q.max().item() >= 50**3  # all three agents on obstacle cells
    h64 = torch.stack([team64.final_cost(2, c, 100.0) for c in PAPER_COMPONENTS])
    ref = solve(sub64.passive, sub64.q, sub64.boundary, h64).log_z
    sol = solve(sub32.passive, sub32.q, sub32.boundary, h64.float())
    assert sol.log_z.dtype == torch.float32 and torch.isfinite(sol.log_z).all()
    start = (20, 21, 4)  # agents at (5,1), (5,2), (1,5): log_z ≈ -100
    assert -150 < ref[0][start].item() < -50
    rel = ((sol.log_z.double() - ref).abs() / ref.abs().clamp_min(1)).max().item()
    assert rel < 1e-4, rel


def test_unreachable_interior_raises_unless_allowed():
    # State 0 only loops to itself: it can never exit.
    P = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q, boundary = torch.ones(3, dtype=torch.float64), torch.tensor([False, False, True])
    h = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="interior state 0 .* cannot reach"):
        solve(P, q, boundary, h)
    sol = solve(P, q, boundary, h, allow_unreachable=True)
    assert sol.log_z[0, 0] == -math.inf and torch.isfinite(sol.log_z[0, 1:]).all()


def test_forbidden_exits():
    P = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    boundary = torch.tensor([False, True, True])
    h = torch.tensor([[0.0, math.inf, 2.0]], dtype=torch.float64)
    sol = solve(P, torch.zeros(3, dtype=torch.float64), boundary, h)
    assert sol.log_z[0, 0].item() == pytest.approx(math.log(0.5) - 2.0, abs=1e-14)


def _ok():
    P = torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64)
    return P, torch.ones(2, dtype=torch.float64), torch.tensor([False, True]), torch.zeros(2, dtype=torch.float64)


@pytest.mark.parametrize(
    "change, error, message",
    [
        (lambda P, q, b, h: (P * 0.9, q, b, h), ValueError, "row-stochastic: row 0 sums to 0.9"),
        (lambda P, q, b, h: (P, q[:1], b, h), ValueError, "q must have the state shape"),
        (lambda P, q, b, h: (P, q * math.nan, b, h), ValueError, "q must be finite"),
        (lambda P, q, b, h: (P, -q, b, h), ValueError, "q must be >= 0"),
        (lambda P, q, b, h: (P, q, b & False, h), ValueError, "boundary is empty"),
        (lambda P, q, b, h: (P, q, b.double(), h), TypeError, "bool mask"),
        (lambda P, q, b, h: (P, q, b, h * math.nan), ValueError, "NaN"),
        (lambda P, q, b, h: (P, q, b, h - math.inf), ValueError, "-inf"),
        (lambda P, q, b, h: (P, q, b, h + math.inf), ValueError, "forbids every exit"),
        (lambda P, q, b, h: (P, q, b, h[None, :0].reshape(0, 2)), ValueError, "F = 0"),
        (lambda P, q, b, h: (P, q, b, h.reshape(1, 1, 2)), ValueError, "h must be"),
        (lambda P, q, b, h: (P, q.float(), b, h), TypeError, "q is torch.float32"),
        (lambda P, q, b, h: (P, q, b, h.float()), TypeError, "h is torch.float32"),
    ],
)
def test_bad_inputs(change, error, message):
    with pytest.raises(error, match=message):
        solve(*change(*_ok()))


def test_bad_options():
    with pytest.raises(ValueError, match="method"):
        solve(*_ok(), method="magic")
    with pytest.raises(ValueError, match="lam"):
        solve(*_ok(), lam=0.0)
    for options, message in (
        ({"tol": 0.0}, "tol must be a positive finite number"),
        ({"tol": -1e-3}, "tol must be a positive finite number"),
        ({"tol": math.nan}, "tol must be a positive finite number"),
        ({"max_iter": 0}, "max_iter must be an integer >= 1, got 0"),
        ({"max_iter": 2.5}, "max_iter must be an integer >= 1, got 2.5"),
    ):
        with pytest.raises(ValueError, match=message):
            check_options(**options)  # what a caller checks before any work; solve checks the same
        with pytest.raises(ValueError, match=message):
            solve(*_ok(), **options)


def test_unconverged_solution_says_how_far_it_got():
    factors, q, boundary, h = random_problem((6, 7), seed=3, q_scale=0.02, boundary_fraction=0.05)
    sol = solve(KroneckerPassive(factors), q, boundary, h, method="fixed_point", max_iter=20)
    assert not sol.converged and sol.iterations == 20 and sol.tol == 1e-12
    assert sol.error_estimate > sol.tol
    assert sol.describe().startswith("20 iterations (fixed_point), error estimate ") and "> tol 1e-12" in sol.describe()


def test_residual_history_and_callback():
    seen = []
    sol = solve(*_ok(), callback=lambda it, change: seen.append((it, change)))
    assert [it for it, _ in seen] == list(range(1, len(seen) + 1))
    assert len(sol.history) == len(seen) and sol.residual < 1e-12


def _dense_residual(P, q, boundary, h, log_z, lam=1.0):
    """``max |T(log_z) - log_z| / (1 + |log_z|)`` with ``T`` from the dense matrix, in linear space."""
    flat = log_z.reshape(log_z.shape[0], -1)
    new = -q.reshape(-1) / lam + torch.log(torch.exp(flat) @ P.T)
    new = torch.where(boundary.reshape(-1), -h.reshape(h.shape[0], -1) / lam, new)
    return float(((new - flat).abs() / (1 + new.abs())).max())


@pytest.mark.parametrize("method,max_iter", [("fixed_point", 100_000), ("fixed_point", 7), ("krylov", 100_000)])
def test_residual_is_one_bellman_step_of_the_returned_log_z(method, max_iter):
    # Read on first access, not computed by the solve: it must still be the returned log_z's own.
    factors, q, boundary, h = random_problem((4, 3, 5), seed=3)
    K = KroneckerPassive(factors)
    sol = solve(K, q, boundary, h, method=method, max_iter=max_iter)
    expected = _dense_residual(K.dense(), q, boundary, h, sol.log_z)
    assert expected > 0 and sol.converged == (max_iter > 7)
    # Both are one step in float64 from the same log_z (|log_z| < 30): they differ by rounding.
    assert sol.residual == pytest.approx(expected, rel=1e-6, abs=1e-14)
    assert sol.residual is sol.residual and f"residual {sol.residual:.3g}" in sol.describe()
