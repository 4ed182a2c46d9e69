"""Composition, controls, policy evaluation, team runs and grid teams against dense float64 oracles
on small problems, and the refusals of inputs they cannot use."""

import math
from dataclasses import replace
from functools import partial

import pytest
import torch

from torch_lsoc import AgentGraph, compose_final_cost, compose_log_z, kernel_log_weights
from torch_lsoc.discrete import (
    KroneckerPassive,
    SolvedComponents,
    SubsystemPolicy,
    composite_joint_control,
    evaluate_matrix_policy,
    evaluate_policy,
    joint_control,
    local_control,
    run_team,
    solve,
    solve_basis,
)
from torch_lsoc.models import GridObstacleCost, GridPairDistanceCost, GridTeam, GridWorld
from torch_lsoc.studies import discrete_study

from ..studies.test_discrete import problem
from .oracles import random_problem, random_stochastic

F64 = torch.float64


def _chain_with_a_one_sided_state():
    """States 0..4, exits 0 and 4; state 1 reaches only exit 0 and state 3 only exit 4."""
    P = torch.tensor([[1, 0, 0, 0, 0], [.5, .5, 0, 0, 0], [0, 1 / 3, 1 / 3, 1 / 3, 0], [0, 0, 0, .5, .5], [0, 0, 0, 0, 1.]], dtype=F64)
    return P, torch.ones(5, dtype=F64), torch.tensor([True, False, False, False, True])


def test_composite_control_of_basis_components_that_cannot_exit_somewhere_is_the_control_of_the_composite():
    # Each basis component has G[Z^f] = 0 at the states that only reach the other exit: its own
    # control is undefined there and its mixing weight 0, so the composite is the other component's.
    P, q, boundary = _chain_with_a_one_sided_state()
    basis = solve_basis(P, q, boundary).log_z
    states = torch.arange(5)[:, None]
    log_w = torch.tensor([0.0, -0.5], dtype=F64)
    mixture, weights = composite_joint_control(basis, log_w, P, states)
    direct = joint_control(compose_log_z(basis, log_w), P, states)
    assert not mixture.log_prob.isnan().any() and not weights.isnan().any()
    torch.testing.assert_close(mixture.log_prob.exp(), direct.log_prob.exp(), rtol=0, atol=1e-15)  # two roundings of a softmax
    torch.testing.assert_close(mixture.log_gain, direct.log_gain, rtol=0, atol=1e-15)


def test_control_at_a_state_with_no_finite_successor_has_no_mass_not_nan():
    P, q, boundary = _chain_with_a_one_sided_state()
    basis = solve_basis(P, q, boundary).log_z
    control = joint_control(basis, P, torch.tensor([[1], [3]]))
    # Component 1 (exit 4) cannot exit from state 1: G = 0 and no move has positive probability.
    assert control.log_gain[1, 0] == -math.inf and bool((control.log_prob[1, 0] == -math.inf).all())
    assert torch.isfinite(control.log_gain[0, 0]) and torch.isfinite(control.log_gain[1, 1])
    torch.testing.assert_close(control.log_prob[0, 0].exp().sum(), torch.tensor(1.0, dtype=F64), rtol=0, atol=1e-15)


def test_float32_composite_keeps_log_probabilities_its_mixing_weight_underflows():
    # W_1 = e^-120 / (1 + e^-120) underflows float32, but the composite's move to state 1 from
    # state 1 has log-probability log W_1 + log u^1 ≈ -120 + log(0.5): representable in log space.
    P, q, boundary = _chain_with_a_one_sided_state()
    log_z = torch.tensor([[0.0, -1.0, -2.0, -math.inf, -math.inf], [-math.inf, -5.0, -1.0, 0.0, 0.0]], dtype=F64)
    log_w = torch.tensor([0.0, -120.0], dtype=F64)
    states = torch.tensor([[1], [2]])
    wide, _ = composite_joint_control(log_z, log_w, P, states)
    narrow, _ = composite_joint_control(log_z.float(), log_w.float(), P.float(), states)
    assert bool(torch.isfinite(wide.log_prob[0, 1, 1]))
    # float32 round-off of values near 118: a few ulps (ulp 7.6e-6).
    torch.testing.assert_close(narrow.log_prob.double(), wide.log_prob, rtol=0, atol=1e-4)


def test_composite_where_no_component_of_positive_weight_can_exit_has_no_mass_and_zero_weights():
    P, q, boundary = _chain_with_a_one_sided_state()
    basis = solve_basis(P, q, boundary).log_z
    # Only the exit-4 component has weight: state 1 reaches only exit 0.
    mixture, weights = composite_joint_control(basis, torch.tensor([-math.inf, 0.0], dtype=F64), P, torch.tensor([[1], [3]]))
    assert mixture.log_gain[0, 0] == -math.inf and bool((mixture.log_prob[0, 0] == -math.inf).all())
    assert torch.equal(weights[:, 0], torch.zeros(2, dtype=F64)) and torch.equal(weights[:, 1], torch.tensor([0.0, 1.0], dtype=F64))


def _two_agent_problem():
    """Agents 1 and 2 with 3 states each, both acting on one joint problem (subsystem (1, 2))."""
    g = torch.Generator().manual_seed(0)
    factors = [random_stochastic(3, generator=g) for _ in range(2)]
    K = KroneckerPassive(factors)
    q = torch.rand(3, 3, generator=g, dtype=F64) + 0.5
    boundary = torch.zeros(3, 3, dtype=torch.bool)
    boundary[0, 0] = boundary[2, 1] = True
    h = torch.rand(3, 3, generator=g, dtype=F64) * 3
    return K, q, boundary, h, solve(K, q, boundary, h).log_z[0]


def test_team_costs_agree_with_the_exact_expectation_of_the_product_of_local_marginals():
    # Both agents act at once, each on its own marginal of the joint control: the team moves by
    # the product of the marginals, and each agent's expected cost solves a linear system over it.
    K, q, boundary, h, log_z = _two_agent_problem()
    states = torch.cartesian_prod(torch.arange(3), torch.arange(3))
    control = joint_control(log_z, K, states)
    u1, u2 = control.local(0)[0], control.local(1)[0]  # (9, D) log-probabilities
    kl1 = u1 - control.log_passive[0]
    kl2 = u2 - control.log_passive[1]
    both = (u1[:, :, None] + u2[:, None, :]).exp()  # (9, D1, D2)
    nxt = control.successors[0][:, :, None] * 3 + control.successors[1][:, None, :]
    T = torch.zeros(9, 9, dtype=F64).scatter_add_(1, nxt.reshape(9, -1), both.reshape(9, -1))
    step = [q.reshape(-1) + (both * torch.where(both > 0, kl, 0)).sum((1, 2)) for kl in (kl1[:, :, None], kl2[:, None, :])]
    b, interior = boundary.reshape(-1), ~boundary.reshape(-1)
    A = torch.eye(int(interior.sum()), dtype=F64) - T[interior][:, interior]
    exact = [torch.linalg.solve(A, c[interior] + T[interior][:, b] @ h.reshape(-1)[b])[-1] for c in step]  # start (2, 2): last
    policies = {j: SubsystemPolicy(j, (1, 2), K, q, boundary, log_z, h) for j in (1, 2)}
    E = 20000
    run = run_team(policies, torch.tensor([2, 2]), torch.tensor([0, 0]), episodes=E, max_steps=400, generator=torch.Generator().manual_seed(1))
    assert bool((run.freeze_steps >= 0).all())  # P(not frozen in 400 steps) is negligible: no truncation bias
    for a in range(2):
        mean, sem = run.costs[:, a].mean().item(), run.costs[:, a].std().item() / math.sqrt(E)
        assert abs(mean - exact[a].item()) < 4 * sem, (a, mean, exact[a].item(), sem)  # 4 standard errors of the mean


def test_seeded_team_runs_repeat_exactly():
    K, q, boundary, h, log_z = _two_agent_problem()
    policies = {j: SubsystemPolicy(j, (1, 2), K, q, boundary, log_z, h) for j in (1, 2)}
    a, b = (run_team(policies, torch.tensor([2, 2]), torch.tensor([0, 0]), episodes=64, generator=torch.Generator().manual_seed(7)) for _ in range(2))
    assert torch.equal(a.states, b.states) and torch.equal(a.costs, b.costs) and torch.equal(a.freeze_steps, b.freeze_steps)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(central=2), r"policies\[1\] is the policy of agent 2: its central agent must be 1"),
        (dict(members=(2, 3)), r"policies\[1\].members must be distinct agent ids in 1..2, got \[2, 3\]"),
        (dict(members=(1, 1)), r"policies\[1\].members must be distinct agent ids in 1..2, got \[1, 1\]"),
        (dict(members=(2,)), r"policies\[1\].members \[2\] must include its central agent 1"),
        (dict(members=(1,)), r"policies\[1\] has 1 members \[1\], but its q is \(3, 3\)"),
        (dict(passive=KroneckerPassive([torch.eye(3, dtype=F64)])), r"policies\[1\].passive has the state shape \(3,\), but its q is \(3, 3\)"),
        (dict(boundary="float"), r"policies\[1\].boundary must be a bool mask of shape \(3, 3\), got torch.float64"),
    ],
)
def test_a_subsystem_policy_that_cannot_act_for_its_agent_is_refused(change, message):
    # These ran with an IndexError, a zip() error, a bitwise_and error, or silently (agent 1 read twice).
    K, q, boundary, h, log_z = _two_agent_problem()
    fields = dict(central=1, members=(1, 2), passive=K, q=q, boundary=boundary, log_z=log_z, final_cost=h)
    fields.update(change)
    if fields["boundary"] == "float":
        fields["boundary"] = boundary.double()
    policies = {1: SubsystemPolicy(**fields), 2: SubsystemPolicy(2, (1, 2), K, q, boundary, log_z, h)}
    with pytest.raises(ValueError, match=message):
        run_team(policies, torch.tensor([2, 2]), torch.tensor([0, 0]), generator=torch.Generator().manual_seed(0))


def test_an_agent_at_a_state_from_which_its_policy_cannot_exit_is_a_clear_error():
    # State 1 is absorbing and interior: log_z = -inf there. multinomial failed on NaN probabilities.
    P = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0.5, 0, 0.5]], dtype=F64)
    q, boundary, h = torch.ones(3, dtype=F64), torch.tensor([True, False, False]), torch.zeros(3, dtype=F64)
    log_z = solve(P, q, boundary, h, allow_unreachable=True).log_z[0]
    policies = {1: SubsystemPolicy(1, (1,), KroneckerPassive([P]), q, boundary, log_z, h)}
    with pytest.raises(ValueError, match=r"agent 1 cannot move in episode 0 at step 1: its subsystem's joint state \[1\]"):
        run_team(policies, torch.tensor([1]), torch.tensor([0]), generator=torch.Generator().manual_seed(0))
    fine = run_team(policies, torch.tensor([2]), torch.tensor([0]), episodes=50, generator=torch.Generator().manual_seed(0))
    assert bool(fine.success.all())


def _trap_chain():
    """States 0, 1 interior; exits 2 (cost 2) and 3 (cost 1)."""
    P = torch.tensor([[.4, .3, .2, .1], [.3, .4, .1, .2], [0, 0, 1, 0], [0, 0, 0, 1.]], dtype=F64)
    return P, torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=F64), torch.tensor([False, False, True, True]), torch.tensor([0.0, 0.0, 2.0, 1.0], dtype=F64)


def test_a_policy_that_never_exits_has_infinite_value_not_a_singular_solve():
    # U keeps states 0 and 1 among themselves: V = +inf (q > 0 forever, and never a first exit).
    # evaluate_matrix_policy returned -1.2e16 with a Bellman residual of 1.6e-16, evaluate_policy 0.
    P, q, boundary, h = _trap_chain()
    U = P.clone()
    U[:2, 2:] = 0
    U[:2] /= U[:2].sum(1, keepdim=True)
    expected = torch.tensor([[math.inf, math.inf, 2.0, 1.0]], dtype=F64)
    assert torch.equal(evaluate_matrix_policy(U, P, q, boundary, h).value, expected)
    phi = torch.tensor([0.0, 0.0, -math.inf, -math.inf], dtype=F64)  # the same policy as a desirability
    value = evaluate_policy(phi, P, q, boundary, h)
    assert torch.equal(value.value, expected) and value.converged


def test_a_state_that_reaches_a_trap_with_positive_probability_has_infinite_value():
    # State 0 stays put forever; state 1 moves to it with probability 0.3 (this raised a LinAlgError).
    P, q, boundary, h = _trap_chain()
    U = P.clone()
    U[0] = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    assert torch.equal(evaluate_matrix_policy(U, P, q, boundary, h).value, torch.tensor([[math.inf, math.inf, 2.0, 1.0]], dtype=F64))
    # Only state 0 trapped, state 1 avoiding it: state 1's value is a 1-state solve.
    U[1] = torch.tensor([0, 0.4, 0.1, 0.2], dtype=F64) / 0.7
    kl = (U[1, 1:] * (U[1, 1:] / P[1, 1:]).log()).sum()
    v1 = (q[1] + kl + U[1, 2] * h[2] + U[1, 3] * h[3]) / (1 - U[1, 1])
    value = evaluate_matrix_policy(U, P, q, boundary, h).value
    assert value[0, 0] == math.inf
    torch.testing.assert_close(value[0, 1], v1, rtol=1e-15, atol=0)  # a few roundings of a scalar formula


def test_policy_value_does_not_depend_on_a_constant_added_to_the_desirability():
    # u ∝ p̄ e^(φ + c) is the policy of φ; at c = 1e4 the KL term cancelled two ~1e4 numbers and
    # the value was 3.3e-7 off, reported converged with a residual of 9e-13.
    factors, q, boundary, h = random_problem((4, 5), n_tasks=1, seed=3)
    K = KroneckerPassive(factors)
    phi = torch.randn((4, 5), generator=torch.Generator().manual_seed(0), dtype=F64)
    P = K.dense()
    U = torch.softmax(torch.where(P > 0, P.log(), -math.inf) + phi.reshape(1, -1), 1)
    dense = evaluate_matrix_policy(U, K, q, boundary, h[0]).value
    for offset in (1e4, -1e4):
        shifted = evaluate_policy(phi + offset, K, q, boundary, h[0])
        # φ + 1e4 itself rounds φ by up to 1e4 ε ≈ 2e-12: that, not the evaluation, bounds the agreement.
        torch.testing.assert_close(shifted.value, dense, rtol=0, atol=1e-10)


def test_policy_and_final_costs_of_different_task_counts_are_refused_clearly():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=3, seed=3)
    K = KroneckerPassive(factors)
    log_z = solve(K, q, boundary, h[:2]).log_z
    with pytest.raises(ValueError, match="policy_log_z holds 2 tasks and h 3: give as many of each, or one of either"):
        evaluate_policy(log_z, K, q, boundary, h)
    # One of either broadcasts.
    assert evaluate_policy(log_z[:1], K, q, boundary, h).value.shape == (3, 4, 5)


def test_an_edge_that_is_not_a_pair_is_refused_naming_it():
    # AgentGraph(2, (1, 2)) (one edge, not wrapped in a list) raised "'int' object is not iterable".
    with pytest.raises(ValueError, match=r"edges must be pairs \(i, j\) of agent ids, got the edge 1"):
        AgentGraph(2, (1, 2))
    assert AgentGraph(3, torch.tensor([[1, 2], [2, 3]])).edges == ((1, 2), (2, 3))


def test_grid_cells_and_flat_indices_outside_the_grid_are_refused():
    grid = GridWorld(3, 4)
    assert [grid.cell(i) for i in (0, 3, 4, 11)] == [(1, 1), (1, 4), (2, 1), (3, 4)]
    assert all(grid.index(grid.cell(i)) == i for i in range(12))
    # cell(12) was (4, 1) and cell(-1) (0, 4): cells of no grid.
    for index in (12, -1, 2.5):
        with pytest.raises(ValueError, match=rf"cell index {index} is not a flat index of the 3×4 grid \(0..11\)"):
            grid.cell(index)
    with pytest.raises(ValueError, match=r"cell 5 must be two integers \(row, col\)"):
        grid.index(5)


def test_a_cost_term_without_one_axis_per_member_is_refused():
    # An (S,) term of a 2-member subsystem broadcast along agent 2's axis: a cost of agent 2's cell.
    grid, graph, goals = GridWorld(3, 3), AgentGraph(2, [(1, 2)]), {1: [(1, 1)], 2: [(3, 3)]}

    def per_cell(grid, members, dtype, device):
        return torch.arange(grid.n_cells, dtype=dtype, device=device)

    with pytest.raises(ValueError, match=r"subsystem 1 \(members \[1, 2\]\) gave shape \(9,\): it must have one axis per member"):
        GridTeam(grid, graph, goals, {1: [per_cell], 2: []}, dtype=F64)
    team = GridTeam(grid, graph, goals, {1: [lambda *args: 1.5, GridObstacleCost()], 2: []}, dtype=F64)  # numbers broadcast
    torch.testing.assert_close(team.subsystems[1].q, torch.full((9, 9), 1.5 + 2.5**2, dtype=F64), rtol=0, atol=0)


def test_a_distance_cost_between_an_agent_and_itself_is_refused():
    # It was accepted and always 0.
    with pytest.raises(ValueError, match=r"GridPairDistanceCost couples two different agents, got \[1, 1\]"):
        GridPairDistanceCost(3.5, (1, 1))


@pytest.mark.parametrize("lam", [0.0, -1.0, math.nan, math.inf])
def test_a_composite_final_cost_at_a_temperature_that_is_not_finite_and_positive_is_refused(lam):
    # λ = 0, NaN or inf gave NaN everywhere; λ = -1 a finite composite of the wrong sign convention.
    h = torch.tensor([[1.0, 2.0], [3.0, 0.0]], dtype=F64)
    with pytest.raises(ValueError, match="lam must be finite and positive"):
        compose_final_cost(h, torch.log(torch.tensor([0.5, 0.5], dtype=F64)), lam)


def test_composite_final_cost_against_its_definition():
    h = torch.tensor([[1.0, 2.0, math.inf], [3.0, 0.0, math.inf]], dtype=F64)
    w = torch.tensor([0.25, 0.75], dtype=F64)
    lam = 0.7
    expected = -lam * torch.log((w[:, None] * torch.exp(-h / lam)).sum(0))
    torch.testing.assert_close(compose_final_cost(h, w.log(), lam), expected, rtol=1e-15, atol=0)  # a few roundings


def test_kernel_weights_whose_exponents_all_overflow_are_refused_not_nan():
    # A squared distance times the precision of inf for every component: log_softmax of all -inf is NaN.
    with pytest.raises(ValueError, match="the kernel exponents .* overflow torch.float64 for all 2 components"):
        kernel_log_weights(torch.tensor([[0.0], [5.0]], dtype=F64), torch.tensor([2.0], dtype=F64), 1e308)
    # One finite exponent is a proper limit: that component alone.
    log_w = kernel_log_weights(torch.tensor([[0.0], [1e200]], dtype=F64), torch.tensor([1.0], dtype=F64), 1.0)
    assert torch.equal(log_w, torch.tensor([0.0, -math.inf], dtype=F64))


def test_a_local_control_of_a_member_axis_outside_the_joint_state_is_refused():
    # member=-1 summed over every axis and returned (F, B) zeros with the last member's successors.
    factors, q, boundary, h = random_problem((3, 4), n_tasks=1, seed=0)
    K = KroneckerPassive(factors)
    log_z = solve(K, q, boundary, h).log_z
    states = torch.tensor([[0, 1], [2, 3]])
    for member in (-1, 2, 0.5):
        with pytest.raises(ValueError, match=rf"member must be a member axis 0..1 of the joint state, got {member}"):
            local_control(log_z, K, states, member)
    log_prob, successors = local_control(log_z, K, states, 1)
    assert log_prob.shape == (1, 2, K.factors[1].max_successors) and successors.shape == (2, K.factors[1].max_successors)


def test_obstacle_costs_are_built_in_the_teams_dtype():
    # The values went through float32 first: 0.1 became 0.10000000149011612 in a float64 team.
    grid = GridWorld(2, 2, [(1, 1)])
    o = GridObstacleCost(weight=1.0, obstacle=0.1, free=0.3)(grid, (1,), F64, None)
    assert o.dtype == F64 and o.tolist() == [0.1, 0.3, 0.3, 0.3]
    pair = GridObstacleCost(weight=2.0, obstacle=0.1, free=0.3)(grid, (1, 2), F64, None)
    assert pair[0, 0].item() == 2.0 * 0.1 * 0.1 and pair[1, 2].item() == 2.0 * 0.3 * 0.3


@pytest.mark.parametrize("option", [dict(allow_unreachable=True), dict(callback=lambda iteration, change: None)])
def test_the_study_runs_with_solver_options_that_the_basis_solve_sets_itself(option):
    # The basis solve got them twice: "solve_basis() got multiple values for keyword argument",
    # after every component had been solved.
    p = replace(problem(), solver=partial(solve, tol=1e-13, **option))
    result = discrete_study(p, episodes=5, max_steps=10, generator=torch.Generator().manual_seed(0), progress=False)
    assert all(s.converged for s in result.solved_basis.values())
    assert all(r.basis_vs_resolved_max_abs < 1e-9 for r in result.subsystems.values())  # both solves to 1e-13 relative


def test_policy_value_where_the_desirability_spans_1e5_is_exact_at_the_shallow_states():
    # The KL term E_u[φ] - log G[e^φ] took E_u[φ] with one shift per task, max |φ| = 1e5: an
    # error ~ ε · 1e5 at every state, 1.5e-11 to 4.7e-11 relative in V on these problems.
    for seed in range(4):
        factors, q, boundary, h = random_problem((6, 5), n_tasks=1, seed=seed)
        K = KroneckerPassive(factors)
        P = K.dense()
        g = torch.Generator().manual_seed(seed)
        phi = torch.randn((6, 5), generator=g, dtype=F64)
        deep = torch.rand((6, 5), generator=g) < 0.3
        phi, q = torch.where(deep, phi - 1e5, phi), torch.where(deep, q + 1e5, q)
        U = torch.softmax(torch.where(P > 0, P.log(), -math.inf) + phi.reshape(1, -1), 1)
        dense = evaluate_matrix_policy(U, K, q, boundary, h[0]).value
        value = evaluate_policy(phi, K, q, boundary, h[0]).value
        # What remains is the linear solve's own log-space products (one shift per task): measured
        # up to 1.4e-12 relative.
        assert ((value - dense).abs() / (1 + dense.abs())).max().item() < 5e-12, seed


def _damaged_central_header(path, offset: int, value: int) -> None:
    """Overwrite the 2-byte field at ``offset`` of the archive's first central directory record."""
    data = bytearray(path.read_bytes())
    start = data.index(b"PK\x01\x02")
    data[start + offset : start + offset + 2] = value.to_bytes(2, "little")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "offset, value, reason",
    [(10, 99, "That compression method is not supported"), (8, 1, "is encrypted, password required")],
)
def test_a_components_file_with_a_damaged_zip_header_is_one_clear_error(tmp_path, offset, value, reason):
    # zipfile's NotImplementedError (an unknown compression method) and RuntimeError (an
    # encryption flag) came out of the CRC scan as they were, naming no file; the member is named.
    factors, q, boundary, h = random_problem((4, 3), n_tasks=2, seed=0)
    path = SolvedComponents.from_solution(solve(KroneckerPassive(factors), q, boundary, h)).save(tmp_path / "c.pt")
    loaded = SolvedComponents.load(path)
    assert torch.equal(loaded.log_z, solve(KroneckerPassive(factors), q, boundary, h).log_z) and torch.equal(loaded.problem.q, q)
    _damaged_central_header(path, offset, value)
    with pytest.raises(ValueError, match=rf"c.pt is corrupted: its member \S+ cannot be read \(.*{reason}"):
        SolvedComponents.load(path)


def test_running_costs_that_are_not_a_list_of_terms_are_refused_naming_the_agent():
    # {1: GridObstacleCost()} raised "'GridObstacleCost' object is not iterable", {1: [3.0]} "'float' object is not callable".
    grid, graph, goals = GridWorld(3, 3), AgentGraph(1, []), {1: [(1, 1)]}
    for costs in ({1: GridObstacleCost()}, {1: [3.0]}):
        with pytest.raises(ValueError, match="running costs of agent 1 must be a list of cost terms"):
            GridTeam(grid, graph, goals, costs, dtype=F64)


def test_the_largest_solve_counts_a_goal_cell_given_twice_once():
    # The memory bound counted [(2, 2), (2, 2)] as two cells: a "lower bound" with twice the basis (4 tasks, not 2).
    grid, graph = GridWorld(3, 3), AgentGraph(2, [(1, 2)])
    goals = {1: [(2, 2), (2, 2)], 2: [[2, 2], (3, 3)]}
    size = GridTeam.largest_solve(grid, graph, goals, 1, F64)
    team = GridTeam(grid, graph, goals, {1: [], 2: []}, dtype=F64)
    assert size.n_boundary == int(team.subsystems[1].boundary.sum()) == 2
