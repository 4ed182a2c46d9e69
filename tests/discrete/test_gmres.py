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
