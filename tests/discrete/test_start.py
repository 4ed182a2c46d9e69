import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, solve
from torch_lsoc.discrete._fixed_point import relative_change
from torch_lsoc.discrete._problem import make_problem
from torch_lsoc.discrete._start import reachable, warm_start

from .oracles import direct_log_z, random_problem, random_stochastic


def _problem():
    factors, q, boundary, h = random_problem((4, 3, 5), seed=5)
    K = KroneckerPassive(factors)
    return K, q, boundary, h, direct_log_z(K.dense(), q, boundary, h)


@pytest.mark.parametrize("start", ["above", "perturbed", "partly -inf", "far below"])
def test_warm_starts_reach_the_direct_solve(start):
    K, q, boundary, h, ref = _problem()
    g = torch.Generator().manual_seed(1)
    init = {
        "above": "above",
        "perturbed": ref + torch.randn(ref.shape, generator=g, dtype=ref.dtype),  # neither sub- nor super-solution
        "partly -inf": torch.where(torch.rand(ref.shape, generator=g) < 0.5, ref, -math.inf),
        "far below": torch.full(ref.shape[1:], -1e3, dtype=ref.dtype),  # one start for every task
    }[start]
    for method in ("fixed_point", "krylov"):
        sol = solve(K, q, boundary, h, init=init, method=method)
        assert sol.converged
        # Tolerance 1e-12 relative in log space; |log_z| < 30 here.
        torch.testing.assert_close(sol.log_z, ref, rtol=0, atol=1e-10)


def test_start_from_the_solution_stops_at_once():
    K, q, boundary, h, ref = _problem()
    cold, warm = solve(K, q, boundary, h), solve(K, q, boundary, h, init=ref)
    assert warm.converged and warm.iterations < cold.iterations / 3


def test_above_falls_monotonically():
    K, q, boundary, h, ref = _problem()
    iterates = [solve(K, q, boundary, h, init="above", method="fixed_point", max_iter=n).log_z for n in (1, 2, 3, 6)]
    for earlier, later in zip(iterates, iterates[1:], strict=False):
        assert bool((later <= earlier).all())
    assert bool((iterates[-1] >= ref - 1e-12).all())  # a super-solution stays above the solution


def test_reachable_set_and_unreachable_starts():
    # State 0 only loops to itself at cost 0: every constant is a fixed point there, so only
    # the reachability check can tell that it cannot exit.
    P = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q, boundary = torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64), torch.tensor([False, False, True])
    h = torch.zeros(3, dtype=torch.float64)
    assert reachable(make_problem(P, q, boundary, h)).tolist() == [[False, True, True]]
    with pytest.raises(ValueError, match="interior state 0 .* cannot reach"):
        solve(P, q, boundary, h, init=torch.zeros(3, dtype=torch.float64))
    sol = solve(P, q, boundary, h, init=torch.zeros(3, dtype=torch.float64), allow_unreachable=True)
    assert sol.converged and sol.log_z[0, 0] == -math.inf
    # Z_1 = e^-1 (Z_1 + 1) / 2: the solver's tolerance is 1e-12 relative, |log_z| < 2.
    assert sol.log_z[0, 1].item() == pytest.approx(math.log(0.5 / (math.e - 0.5)), abs=1e-10)


def test_forbidden_exits_per_task_in_the_reachable_set():
    P = torch.tensor([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    boundary = torch.tensor([False, True, True])
    h = torch.tensor([[0.0, math.inf, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q = torch.ones(3, dtype=torch.float64)
    assert reachable(make_problem(P, q, boundary, h)).tolist() == [[False, False, True], [True, True, True]]


def test_change_counts_a_state_that_falls_to_minus_inf():
    old = torch.tensor([[0.0, -math.inf, -1.0]], dtype=torch.float64)
    assert relative_change(torch.tensor([[0.0, -math.inf, -1.0]], dtype=torch.float64), old).item() == 0
    assert relative_change(torch.tensor([[0.0, -math.inf, -math.inf]], dtype=torch.float64), old).item() == math.inf
    assert relative_change(torch.tensor([[0.0, 2.0, -1.0]], dtype=torch.float64), old).item() == math.inf


@pytest.mark.parametrize("block", [7, 1 << 19])  # many column blocks (one of them short), or one
def test_change_is_the_per_task_max_over_every_block(monkeypatch, block):
    monkeypatch.setattr("torch_lsoc.discrete._fixed_point.CHANGE_BLOCK", block)
    g = torch.Generator().manual_seed(0)
    old = torch.randn(3, 5, 9, generator=g, dtype=torch.float64) * 10
    new = old + torch.randn(3, 5, 9, generator=g, dtype=torch.float64)
    old[2], new[2] = -math.inf, -math.inf  # a task that stays -inf: no change
    old[1, 4, 8] = -math.inf  # turned finite in the last block: an infinite change
    expected = ((new - old).abs() / (1 + new.abs())).flatten(1)
    expected = torch.nan_to_num(expected, nan=0.0, posinf=math.inf).amax(1)
    assert expected[1] == math.inf and expected[2] == 0
    torch.testing.assert_close(relative_change(new, old), expected, rtol=0, atol=0)


@pytest.mark.parametrize(
    "init, error, message",
    [
        (torch.zeros(2, 3, 3, dtype=torch.float64), ValueError, r"init must be \(1, \*\(3,\)\) or \(3,\)"),
        (torch.tensor([0.0, math.nan, 0.0], dtype=torch.float64), ValueError, "NaN or \\+inf at state 1"),
        (torch.tensor([0.0, math.inf, 0.0], dtype=torch.float64), ValueError, "NaN or \\+inf"),
        (torch.zeros(3), TypeError, "init is torch.float32"),
        ("below", ValueError, "init must be a tensor, 'above', 'auto' or None"),
        ([0.0, 0.0, 0.0], TypeError, "init must be a torch.Tensor"),
    ],
)
def test_bad_starts(init, error, message):
    P = torch.tensor([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    with pytest.raises(error, match=message):
        solve(P, torch.zeros(3, dtype=torch.float64), torch.tensor([False, True, True]), torch.zeros(3, dtype=torch.float64), init=init)


def test_auto_starts_above_on_large_problems_only(monkeypatch):
    """``init="auto"``: ``-inf`` below the size threshold (the same sweeps as ``init=None``), ``"above"`` from it on."""
    from torch_lsoc.discrete import _solve

    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=3)
    passive = KroneckerPassive(factors)
    small = solve(passive, q, boundary, h)
    assert small.history == solve(passive, q, boundary, h, init=None).history
    monkeypatch.setattr(_solve, "AUTO_ABOVE_ENTRIES", h.numel())
    large = solve(passive, q, boundary, h)
    assert large.history == solve(passive, q, boundary, h, init="above").history != small.history
    torch.testing.assert_close(large.log_z, small.log_z, rtol=1e-10, atol=1e-10)


def test_auto_starts_above_where_every_interior_cost_bounds_the_contraction():
    """``init="auto"`` on a small problem whose interior ``q/λ`` is at least 1 everywhere starts above
    (the fixed point contracts by ``e^-1`` or more per sweep there); just below that it starts from ``-inf``."""
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=3)
    passive = KroneckerPassive(factors)
    q = q - q[~boundary].min() + 1.0  # the smallest interior q is exactly 1
    fast = solve(passive, q, boundary, h, lam=1.0)
    assert fast.history == solve(passive, q, boundary, h, lam=1.0, init="above").history
    slow = solve(passive, q, boundary, h, lam=1.01)  # q/λ just below 1 at one state
    assert slow.history == solve(passive, q, boundary, h, lam=1.01, init=None).history


def test_newton_from_above_converges():
    """Newton's first step from a super-solution lands far below; the steps after it rise to the
    solution (slow mixing on a 6×6 grid, q = 0.0625: the fixed point hands over to Krylov)."""
    from torch_lsoc import AgentGraph
    from torch_lsoc.models import GridObstacleCost, GridTeam, GridWorld

    corners = [(1, 1), (1, 6), (6, 1), (6, 6)]
    costs = {1: [GridObstacleCost(weight=0.01)], 2: [GridObstacleCost(weight=0.01)]}
    team = GridTeam(GridWorld(6, 6), AgentGraph(2, [(1, 2)]), {1: corners, 2: corners}, costs, dtype=torch.float64)
    sub = team.subsystems[1]
    h = torch.stack([team.final_cost(1, {1: c, 2: c}, 10.0) for c in corners[:2]])
    above = solve(sub.passive, sub.q, sub.boundary, h, method="krylov", init="above")
    below = solve(sub.passive, sub.q, sub.boundary, h, method="krylov", init=None)
    assert above.converged and above.method == "krylov" and below.converged
    # Both stop at error estimates below 1e-12 relative in log space.
    torch.testing.assert_close(above.log_z, below.log_z, rtol=1e-10, atol=1e-10)


def test_may_fall_only_where_a_finite_interior_state_has_no_finite_successor():
    from torch_lsoc.discrete._fixed_point import may_fall
    from torch_lsoc.discrete._start import warm_start

    # 0 -> 1 -> 2 (boundary): state 0 finite with state 1 at -inf can fall; a start finite on the chain cannot.
    P = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    problem = make_problem(P, torch.ones(3, dtype=torch.float64), torch.tensor([False, False, True]), torch.zeros(3, dtype=torch.float64))
    assert may_fall(problem, torch.tensor([[0.0, -math.inf, 0.0]], dtype=torch.float64))
    assert not may_fall(problem, torch.tensor([[0.0, 5.0, 0.0]], dtype=torch.float64))
    assert not may_fall(problem, torch.tensor([[-math.inf, 5.0, 0.0]], dtype=torch.float64))
    assert warm_start(problem, torch.tensor([0.0, -math.inf, 0.0], dtype=torch.float64), False)[1]
    assert not warm_start(problem, torch.tensor([0.0, 5.0, 0.0], dtype=torch.float64), False)[1]
    K, q, boundary, h, _ = _problem()
    start, gaps = warm_start(make_problem(K, q, boundary, h), "above", False)
    assert not gaps and not may_fall(make_problem(K, q, boundary, h), start)


@pytest.mark.parametrize("start", [None, "above", "partly -inf"])
def test_the_change_without_its_skipped_passes_is_the_same(start):
    """Where the solver skips the NaN and fall passes, the change is the full computation's."""
    from torch_lsoc.discrete._fixed_point import FixedPointRun, bellman_update
    from torch_lsoc.discrete._start import warm_start

    K, q, boundary, h, ref = _problem()
    problem = make_problem(K, q, boundary, h)
    init = {"above": "above", "partly -inf": torch.where(torch.rand(ref.shape, generator=torch.Generator().manual_seed(2)) < 0.5, ref, -math.inf)}.get(start)
    start_, gaps = (None, False) if init is None else warm_start(problem, init, False)
    run = FixedPointRun(problem, False, start_)
    assert gaps or not run.may_fall  # the warm start's flag is never less cautious than the check
    # Independently, on the dense matrix: a finite interior state all of whose successors are -inf.
    finite = (run.log_z > -math.inf).reshape(run.log_z.shape[0], -1)
    has_finite_successor = (finite.to(torch.float64) @ (K.dense() > 0).to(torch.float64).T) > 0
    assert run.may_fall == bool((problem.interior.reshape(-1) & finite & ~has_finite_successor).any())
    if start != "partly -inf":
        assert not run.may_fall  # from -inf the iterates rise; from above every state is finite
    assert run.any_neg_inf == (start != "above")
    for _ in range(6):
        new = bellman_update(problem, run.log_z)
        full = relative_change(new, run.log_z)
        torch.testing.assert_close(relative_change(new, run.log_z, may_fall=run.may_fall, any_neg_inf=run.any_neg_inf), full, rtol=0, atol=0)
        run.step()


def _reachable_by_search(P, boundary, h):
    """``(F, n)`` states with a path to a finite exit, by a search on the dense joint support."""
    support = (P > 0).to(torch.float64)
    interior = ~boundary.reshape(-1)
    can = boundary.reshape(-1) & torch.isfinite(h.reshape(h.shape[0], -1))
    while True:
        grown = can | (interior & ((support @ can.T.to(torch.float64)).T > 0))
        if torch.equal(grown, can):
            return can
        can = grown


@pytest.mark.parametrize("case", ["primitive factors, every exit finite", "forbidden exits", "an absorbing factor state"])
def test_reachable_against_a_search_on_the_joint_matrix(case, monkeypatch):
    import torch_lsoc.discrete._start as start

    factors, q, boundary, h = random_problem((4, 3, 5), seed=7)
    if case == "forbidden exits":  # a third of the exits forbidden in each task, different ones per task
        forbidden = torch.rand(h.shape, generator=torch.Generator().manual_seed(8)) < 0.34
        h = torch.where(forbidden & boundary & (torch.arange(h.numel()).reshape(h.shape) % 7 != 0), math.inf, h)
    if case == "an absorbing factor state":  # member 2's state 3 keeps it there forever, and no exit has it there
        absorbing = factors[2].clone()
        absorbing[3] = torch.nn.functional.one_hot(torch.tensor(3), 5).to(torch.float64)
        factors[2] = absorbing
        boundary = boundary.clone()
        boundary[..., 3] = False
    K = KroneckerPassive(factors)
    expected = _reachable_by_search(K.dense(), boundary, h).reshape(h.shape)
    if case == "primitive factors, every exit finite":  # every state, and no search
        monkeypatch.setattr(start, "leading_to", lambda *a: pytest.fail("searched although every state can exit"))
        assert bool(expected.all())
    else:
        assert not bool(expected.all())  # the case has states that cannot exit: the search must find them
    assert torch.equal(reachable(make_problem(K, q, boundary, h)), expected)


def _far_apart_tasks(seed):
    """20 states, q = 0 on about 80 % of them, 4 tasks whose exits lie near +115, -25, +135 and -155
    (their solutions below -110, above +25, ...), and a standard normal start: above the bound of
    the two tasks whose largest -h/λ is about -110 and -130."""
    g = torch.Generator().manual_seed(seed)
    P = random_stochastic(20, density=0.3, generator=g)
    q = torch.rand(20, generator=g, dtype=torch.float64) * 3 * (torch.rand(20, generator=g) < 0.2)
    boundary = torch.rand(20, generator=g) < 0.1
    boundary[0] = True
    offsets = torch.tensor([110.0, -30.0, 130.0, -160.0], dtype=torch.float64)[:, None]
    h = torch.rand(4, 20, generator=g, dtype=torch.float64) * 10 + offsets
    return P, q, boundary, h, torch.randn(4, 20, generator=g, dtype=torch.float64)


def test_a_start_above_the_largest_exit_value_is_lowered_to_it():
    P, q, boundary, h, init = _far_apart_tasks(0)
    problem = make_problem(P, q, boundary, h)
    bound = problem.boundary_log_z.amax(1, keepdim=True)
    start, _ = warm_start(problem, init, allow_unreachable=False)
    interior = problem.interior.expand_as(start)
    assert torch.equal(start[interior], torch.minimum(init, bound)[interior])
    assert bool((init > bound).any()) and bool((init < bound).any())  # both kinds of state are here


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("method", ["krylov", "auto", "fixed_point"])
def test_newton_from_a_start_above_the_bound_converges_to_the_direct_solve(seed, method):
    # Newton from a start above every exit value diverged here (log_z ~ 1e15 reported converged).
    P, q, boundary, h, init = _far_apart_tasks(seed)
    sol = solve(P, q, boundary, h, init=init, method=method)
    assert sol.converged
    # tol 1e-12 relative to 1 + |log_z|, |log_z| < 200: 1e-9 absolute bounds it.
    torch.testing.assert_close(sol.log_z, direct_log_z(P, q, boundary, h), rtol=0, atol=1e-9)


def test_one_huge_start_entry_neither_hides_its_error_nor_stops_the_run():
    # From 1e12 at one state every sweep's change relative to 1 + |log_z| was ~1e-15: "converged"
    # after 5 sweeps, 1e12 off.
    g = torch.Generator().manual_seed(0)
    P = random_stochastic(10, density=0.5, generator=g)
    q = torch.rand(10, generator=g, dtype=torch.float64)
    boundary = torch.arange(10) == 0
    h = torch.zeros(1, 10, dtype=torch.float64)
    init = torch.zeros(10, dtype=torch.float64)
    init[5] = 1e12
    sol = solve(P, q, boundary, h, 100.0, init=init, method="fixed_point")
    assert sol.converged
    torch.testing.assert_close(sol.log_z, direct_log_z(P, q, boundary, h, 100.0), rtol=0, atol=1e-10)
