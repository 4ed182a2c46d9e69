import math

import numpy as np
import pytest
import torch

from torch_lsoc import compose_final_cost
from torch_lsoc.discrete import KroneckerPassive, compose_basis, fit_weights, nnls, solve_basis

from .oracles import direct_log_z, random_problem


def test_basis_composition_reproduces_any_final_cost():
    factors, q, boundary, _ = random_problem((4, 5), seed=5, boundary_fraction=0.25)
    K = KroneckerPassive(factors)
    basis = solve_basis(K, q, boundary)
    assert basis.log_z.shape[0] == int(boundary.sum())
    h_new = torch.rand(4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 20
    composed = compose_basis(basis.log_z, h_new, boundary)
    ref = direct_log_z(K.dense(), q, boundary, h_new[None])[0]
    torch.testing.assert_close(composed, ref, rtol=0, atol=1e-10)


def test_fit_recovers_weights_of_a_composite():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=3, seed=6, boundary_fraction=0.4)
    log_w_true = torch.log(torch.tensor([0.2, 0.0, 0.8], dtype=torch.float64))
    h_new = compose_final_cost(h, log_w_true)
    fit = fit_weights(h, h_new, boundary)
    assert fit.max_abs_error < 1e-10 and fit.relative_residual < 1e-12
    torch.testing.assert_close(fit.log_weights.exp(), log_w_true.exp(), rtol=0, atol=1e-10)


def test_fit_reports_residual_when_inexact():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=6, boundary_fraction=0.4)
    h_new = torch.rand(4, 5, dtype=torch.float64) * 5
    fit = fit_weights(h, h_new, boundary)
    assert fit.max_abs_error > 1e-3 and fit.relative_residual > 0
    assert (fit.log_weights.exp() >= 0).all()


def test_nnls_matches_scipy():
    scipy_optimize = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(0)
    for _ in range(5):
        A, b = rng.random((12, 5)), rng.random(12) - 0.3
        ours = nnls(torch.from_numpy(A), torch.from_numpy(b)).numpy()
        theirs, _ = scipy_optimize.nnls(A, b)
        np.testing.assert_allclose(ours, theirs, atol=1e-10)


def test_nnls_out_of_iterations_raises():
    # The identity with b = 1 needs one outer iteration per weight: 3.
    A, b = torch.eye(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    torch.testing.assert_close(nnls(A, b, max_iter=3), b, rtol=0, atol=1e-15)
    with pytest.raises(RuntimeError, match="nnls did not converge in max_iter = 2 iterations"):
        nnls(A, b, max_iter=2)


def test_basis_weights_reject_nan():
    boundary = torch.tensor([False, True])
    with pytest.raises(ValueError, match="h_new"):
        compose_basis(torch.zeros(1, 2, dtype=torch.float64), torch.tensor([0.0, math.nan], dtype=torch.float64), boundary)
