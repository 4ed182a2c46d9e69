"""Batched restarted GMRES against a dense direct solve, rows converging at their own pace."""

import torch

from torch_lsoc.discrete._gmres import gmres

F64 = torch.float64


def test_every_row_is_its_own_system_solved_to_the_tolerance():
    g = torch.Generator().manual_seed(0)
    n = 40
    M = torch.eye(n, dtype=F64) - 0.9 * torch.softmax(torch.randn(n, n, generator=g, dtype=F64), 1)  # I − (a sub-stochastic matrix)
    b = torch.randn(3, n, generator=g, dtype=F64)
    b[2] = 0.0  # a zero right-hand side: x = 0 at once
    x, matvecs, rel = gmres(lambda v: v @ M.T, b, rtol=1e-12, restart=10)
    exact = torch.linalg.solve(M, b.T).T
    torch.testing.assert_close(x, exact, rtol=0, atol=1e-10)
    assert bool((rel <= 1e-12).all()) and 0 < matvecs <= 10_000
    assert torch.equal(x[2], torch.zeros(n, dtype=F64))


def test_the_matvec_cap_returns_the_best_so_far_with_its_residual():
    g = torch.Generator().manual_seed(1)
    n = 60
    M = torch.eye(n, dtype=F64) - 0.99 * torch.softmax(torch.randn(n, n, generator=g, dtype=F64), 1)
    b = torch.randn(2, n, generator=g, dtype=F64)
    x, matvecs, rel = gmres(lambda v: v @ M.T, b, rtol=1e-14, restart=3, max_matvecs=6)
    assert matvecs == 6
    true_rel = (b - x @ M.T).norm(dim=1) / b.norm(dim=1)
    torch.testing.assert_close(rel, true_rel, rtol=1e-6, atol=1e-14)  # the reported residual is the real one


def test_a_slowly_mixing_chain_is_solved_to_the_tolerance_with_its_true_residual():
    """A lazy random walk on a 200-state path that leaks 1e-3 a step: Krylov vectors lose their
    orthogonality fast, so the second Gram–Schmidt pass runs; the residual GMRES reports must be
    the true one and the solution the direct solve's."""
    n = 200
    walk = torch.zeros(n, n, dtype=F64)
    idx = torch.arange(n)
    walk[idx, idx] = 0.5
    walk[idx[1:], idx[:-1]] = 0.25
    walk[idx[:-1], idx[1:]] = 0.25
    walk[0, 0] += 0.25
    walk[-1, -1] += 0.25
    M = torch.eye(n, dtype=F64) - 0.999 * walk
    b = torch.randn(2, n, generator=torch.Generator().manual_seed(2), dtype=F64)
    x, matvecs, rel = gmres(lambda v: v @ M.T, b, rtol=1e-11, restart=40)
    exact = torch.linalg.solve(M, b.T).T
    assert bool((rel <= 1e-11).all())
    true_rel = (b - x @ M.T).norm(dim=1) / b.norm(dim=1)
    assert bool((true_rel <= 1e-10).all())
    # The forward error is bounded by the condition number (1.0e3 here) times the relative residual.
    cond = torch.linalg.cond(M).item()
    assert bool(((x - exact).norm(dim=1) / exact.norm(dim=1) <= cond * true_rel).all())
