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


def _forbidden_exit_chain():
    """States 0, 1 interior; exit 2 forbidden (h = +inf), exit 3 at cost 1."""
    P = torch.tensor([[.4, .3, .2, .1], [.3, .4, .1, .2], [0, 0, 1, 0], [0, 0, 0, 1.]], dtype=torch.float64)
    q = torch.tensor([1., 1., 0., 0.], dtype=torch.float64)
    return P, q, torch.tensor([False, False, True, True]), torch.tensor([0., 0., math.inf, 1.], dtype=torch.float64)


def test_a_matrix_policy_that_avoids_a_forbidden_exit_is_finite_and_one_that_enters_it_infinite():
    # The exit term 0 · inf of a policy that never enters the forbidden exit read NaN, spread
    # through the solve to every interior state and was reported converged.
    P, q, boundary, h = _forbidden_exit_chain()
    U = P.clone()
    U[:2, 2] = 0
    U[:2] /= U[:2].sum(1, keepdim=True)
    cost = q + (U * torch.where(U > 0, (U / torch.where(P > 0, P, 1)).log(), 0)).sum(1)
    dense = torch.linalg.solve(torch.eye(2, dtype=torch.float64) - U[:2, :2], cost[:2] + U[:2, 3] * h[3])
    pv = evaluate_matrix_policy(U, P, q, boundary, h)
    assert pv.converged
    torch.testing.assert_close(pv.value[0, :2], dense, rtol=1e-14, atol=0)  # one 2×2 solve's rounding
    assert pv.value[0, 2] == math.inf and pv.value[0, 3] == 1.0
    # The same policy through its desirability (-inf at the forbidden exit), and the passive one that enters it.
    phi = torch.tensor([0., 0., -math.inf, 0.], dtype=torch.float64)
    torch.testing.assert_close(evaluate_policy(phi, P, q, boundary, h).value, pv.value, rtol=1e-13, atol=0)
    entering = evaluate_matrix_policy(P, P, q, boundary, h)
    assert entering.value[0, :3].isinf().all() and entering.value[0, 3] == 1.0


def test_a_matrix_policy_with_nan_entries_is_refused():
    P, q, boundary, h = _forbidden_exit_chain()
    U = P.clone()
    U[0, 0] = math.nan
    with pytest.raises(ValueError, match="U has NaN or infinite entries"):
        evaluate_matrix_policy(U, P, q, boundary, h.nan_to_num(posinf=5.0))


def test_a_float32_task_is_evaluated_as_alone_whatever_it_is_batched_with():
    # Task 0 is ill-conditioned (cond(I - U) ≈ 1e14); batched GMRES kept iterating task 1 after it
    # had converged, its float32 residual norm underflowed to 0, and 14 of its 20 values came out NaN.
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=11)
    passive = KroneckerPassive(factors).to(dtype=torch.float32)
    g = torch.Generator().manual_seed(3)
    torch.randn((2, 4, 5), generator=g, dtype=torch.float64)
    phi = (torch.randn((2, 4, 5), generator=g, dtype=torch.float64) * 30).float()
    q = (q * 30).float()
    both = evaluate_policy(phi, passive, q, boundary, h.float())
    alone = evaluate_policy(phi[1], passive, q, boundary, h[1].float())
    assert alone.converged and not both.value[1].isnan().any()
    # Both solve task 1 to float32's evaluate tolerance 1e-6 relative; 1e-4 bounds the values' difference.
    torch.testing.assert_close(both.value[1], alone.value[0], rtol=1e-4, atol=1e-4)
