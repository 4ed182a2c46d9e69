"""Newton–Krylov: its agreement with the dense solve is in test_solve.py (every method); here, what it must not claim."""

import math

import torch

from torch_lsoc.discrete import KroneckerPassive, solve

from .oracles import random_problem


def test_krylov_step_that_gmres_did_not_solve_is_not_convergence(monkeypatch):
    # A GMRES that stagnates at once returns a zero correction with relative residual 1: the
    # step's size (0) says nothing about the error, so the solve must not claim convergence.
    monkeypatch.setattr(
        "torch_lsoc.discrete._krylov.gmres", lambda apply, b, **kwargs: (torch.zeros_like(b), 1, b.new_ones(b.shape[0]))
    )
    factors, q, boundary, h = random_problem((6, 7), seed=3, q_scale=0.02, boundary_fraction=0.05)
    sol = solve(KroneckerPassive(factors), q, boundary, h, method="krylov", max_iter=200)
    assert sol.method == "krylov" and not sol.converged and sol.error_estimate == math.inf
