import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, evaluate_matrix_policy, evaluate_policy, solve

from .oracles import PAPER_COMPONENTS, paper_team, random_problem


def test_optimal_policy_value_is_minus_lambda_log_z():
    factors, q, boundary, h = random_problem((4, 3, 5), n_tasks=2, seed=2)
    K = KroneckerPassive(factors)
    sol = solve(K, q, boundary, h, lam=0.6)
    pv = evaluate_policy(sol.log_z, K, q, boundary, h, lam=0.6)
    torch.testing.assert_close(pv.value, -0.6 * sol.log_z, rtol=0, atol=1e-10)
    assert pv.converged and pv.linear_residual <= 1e-13


def test_evaluation_out_of_budget_is_not_converged():
    factors, q, boundary, h = random_problem((4, 3, 5), n_tasks=2, seed=2)
    K = KroneckerPassive(factors)
    sol = solve(K, q, boundary, h)
    pv = evaluate_policy(sol.log_z, K, q, boundary, h, max_matvecs=2)
    assert not pv.converged and pv.linear_residual > 1e-13


def test_paper_subsystem_optimal_policy_value():
    team = paper_team()
    sub = team.subsystems[2]
    h = torch.stack([team.final_cost(2, c, 100.0) for c in PAPER_COMPONENTS])
    sol = solve(sub.passive, sub.q, sub.boundary, h)
    pv = evaluate_policy(sol.log_z, sub.passive, sub.q, sub.boundary, h)
    # Values up to 1.3e5: the solve's 1e-12 relative tolerance allows ~1e-7 absolute there.
    rel = ((pv.value - sol.value).abs() / (1 + sol.value.abs())).max().item()
    assert rel < 1e-10, rel


def test_any_policy_against_dense_solve():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=1, seed=4)
    K = KroneckerPassive(factors)
    # A non-optimal desirability policy: a random potential.
    potential = torch.randn(1, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    pv = evaluate_policy(potential, K, q, boundary, h)
    P = K.dense()
    U = P * potential.reshape(1, -1).exp()
    U = U / U.sum(1, keepdim=True)
    direct = evaluate_matrix_policy(U, K, q, boundary, h)
    dense = direct.value
    torch.testing.assert_close(pv.value, dense, rtol=0, atol=1e-10)
    # The same result type as evaluate_policy's: a direct solve, exact to round-off in float64.
    assert direct.converged and direct.matvecs == 0 and direct.linear_residual < 1e-13 and direct.residual < 1e-12
    # float32: U normalised to float32's precision is accepted, and agrees to float32's precision.
    narrow = evaluate_matrix_policy(U.float() / U.float().sum(1, keepdim=True), KroneckerPassive([f.to(dtype=torch.float32) for f in K.factors]),
                                    q.float(), boundary, h.float())
    assert narrow.value.dtype == torch.float32 and narrow.converged
    torch.testing.assert_close(narrow.value.double(), dense, rtol=1e-4, atol=1e-4)
    # The optimum is no worse than any policy (a sanity check of the oracle itself).
    assert (-solve(K, q, boundary, h).log_z <= dense + 1e-10).all()


def test_forbidden_exit_gives_infinite_value():
    P = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    boundary = torch.tensor([False, True, True])
    q = torch.zeros(3, dtype=torch.float64)
    fair = torch.zeros(3, dtype=torch.float64)  # the passive policy
    pv = evaluate_policy(fair, P, q, boundary, torch.tensor([0.0, math.inf, 1.0], dtype=torch.float64))
    assert pv.value[0, 0] == math.inf
    pv = evaluate_policy(fair, P, q, boundary, torch.tensor([0.0, 3.0, 1.0], dtype=torch.float64))
    assert pv.value[0, 0].item() == pytest.approx(2.0, abs=1e-14)  # passive: KL = 0, mean exit cost


def test_matrix_policy_must_be_absolutely_continuous():
    P = torch.tensor([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    U = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="KL cost is infinite"):
        evaluate_matrix_policy(U, P, torch.zeros(3, dtype=torch.float64), torch.tensor([False, True, True]), torch.zeros(3, dtype=torch.float64))
