"""The solver on problems where a Newton step is singular to the dtype: exits hundreds of nats apart."""

import math

import numpy as np
import pytest
import torch
from torch.autograd import forward_ad

from torch_lsoc.discrete import GridStencil, KroneckerPassive, boundary_basis_costs, solve, solve_basis

from .oracles import direct_log_z, random_problem, reflecting_walk


def _exact_single_exit(P, q, boundary, h, exit_state, lam=1.0):
    """``log_z`` where every interior state exits only through ``exit_state``: the direct solve with
    that exit's cost 0, shifted by ``-h/λ`` (e^{-h/λ} itself is 0 in float64); ``-h/λ`` on the boundary."""
    zero = torch.zeros(1, *h.shape, dtype=torch.float64)
    exact = direct_log_z(P, q, boundary, zero, lam) - h[exit_state] / lam
    return torch.where(boundary, -h / lam, exact)


def _relative_error(log_z, exact):
    """``max |log_z - exact| / (1 + |exact|)``, 0 where both are ``-inf``."""
    both = torch.isneginf(log_z) & torch.isneginf(exact)
    return float(((log_z - exact).abs() / (1 + exact.abs())).masked_fill(both, 0).max())


# Interior states 2 and 3 exit only to state 1 (h = 66 878); state 0 (h = 45 640) is an exit no
# interior state reaches, so "above" starts 21 238 nats above the solution, where the policy's
# weight on the exit (e^-21238 relative) is 0 in float64 and Newton's (I - Π) is singular.
FAR_EXITS_P = torch.tensor(
    [
        [0.07119902086413898, 0.5973515351115177, 0.0, 0.33144944402434323],
        [0.0, 0.6629415485079884, 0.3370584514920116, 0.0],
        [0.0, 0.23427760479881876, 0.7657223952011812, 0.0],
        [0.0, 0.0, 0.9076904276714853, 0.09230957232851458],
    ],
    dtype=torch.float64,
)
FAR_EXITS_Q = torch.tensor([802.91599744795508, 0.27940567753406509, 1.7229928612084193, 2.3244992618353013], dtype=torch.float64)
FAR_EXITS_BOUNDARY = torch.tensor([True, True, False, False])
FAR_EXITS_H = torch.tensor([45640.0, 66878.0, 0.0, 0.0], dtype=torch.float64)


@pytest.mark.parametrize("options", [{"method": "krylov", "init": "above"}, {}])
def test_newton_from_above_with_far_exits_is_right_where_it_says_converged(options):
    # GMRES's step on the singular system put both interior states at +6.2e11 (the solution is
    # -6.7e4, and never above the largest -h/λ), where the next corrections were 1e-7 relative
    # to 1 + |log_z|: "converged" at tol 1e-6, 9.3e6 off. q/λ >= 1 on the interior, so the
    # default init is "above" too.
    sol = solve(FAR_EXITS_P, FAR_EXITS_Q, FAR_EXITS_BOUNDARY, FAR_EXITS_H, tol=1e-6, **options)
    exact = _exact_single_exit(FAR_EXITS_P, FAR_EXITS_Q, FAR_EXITS_BOUNDARY, FAR_EXITS_H, 1)
    assert bool((sol.log_z <= -45640.0).all())
    # The error the solve is judged on, against its tolerance 1e-6 (the direct solve: ~1e-16).
    assert sol.converged and _relative_error(sol.log_z[0], exact[0]) <= 1e-6


@pytest.mark.parametrize("exit_cost", [800.0, 20000.0])
def test_default_solve_with_exits_far_apart_converges(exit_cost):
    # A fair coin between staying and exiting at cost exit_cost; the other exit (cost 0) is
    # unreachable. The default (auto, from "above" since q/λ = 1) handed over to Newton at 30
    # sweeps, whose policy there never exits (e^{-exit_cost + 51} is 0): GMRES returned a zero
    # step and the solve stopped after 32 iterations, log_z = -50.8, not converged, with the
    # budget almost whole.
    P = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0.5, 0.5]], dtype=torch.float64)
    q = torch.tensor([0, 0, 1.0], dtype=torch.float64)
    boundary = torch.tensor([True, True, False])
    h = torch.tensor([0, exit_cost, 0], dtype=torch.float64)
    sol = solve(P, q, boundary, h)
    # z = e^-1 (z / 2 + e^{-exit_cost} / 2): log z = -exit_cost - 1 + log(1 / 2 / (1 - 1 / (2e))).
    exact = -exit_cost - 1 + math.log(0.5 / (1 - 0.5 / math.e))
    assert sol.converged
    # The solver's tolerance 1e-12 relative to 1 + |log_z| (2e4 here): 2e-8 absolute, plus round-off.
    assert sol.log_z[0, 2].item() == pytest.approx(exact, rel=0, abs=1e-12 * (1 + abs(exact)) + 1e-9)
    assert sol.log_z[0, 0].item() == 0 and sol.log_z[0, 1].item() == -exit_cost


def test_newton_stall_from_above_restarts_from_below_with_the_budget_left():
    # The iterations count every sweep and operator application of both runs, within max_iter;
    # the callback numbers history's entries.
    P = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0.5, 0.5]], dtype=torch.float64)
    q, boundary = torch.tensor([0, 0, 1.0], dtype=torch.float64), torch.tensor([True, True, False])
    h = torch.tensor([0, 2000.0, 0], dtype=torch.float64)
    seen = []
    sol = solve(P, q, boundary, h, method="krylov", init="above", callback=lambda it, change: seen.append(it))
    assert sol.converged and 32 < sol.iterations < 100
    assert seen == list(range(1, len(sol.history) + 1))
    limited = solve(P, q, boundary, h, method="krylov", init="above", max_iter=33)
    assert limited.iterations <= 33 and not limited.converged


# float32 Newton is left out: from -inf too, its error estimate (2.2e-4, from its floor: a shift 50
# nats from the values at float32's rounding) stays above tol 1e-5 on this walk.
@pytest.mark.parametrize(("dtype", "method"), [(torch.float64, "auto"), (torch.float64, "fixed_point"), (torch.float64, "krylov"),
                                               (torch.float32, "auto"), (torch.float32, "fixed_point")])
def test_a_start_above_an_exit_reward_that_the_sweeps_leave_slowly_starts_again_from_below(dtype, method):
    # A walk of 30 states, q = λ = 1 (so the default start is "above"), a reward of 50 at one exit:
    # from 50 the iterates fall about 1 a sweep, and their change relative to 1 + |log_z| grows
    # while they do, which had stopped every method after 24 sweeps, not converged and 24 off.
    n = 30
    P, q = reflecting_walk(n), torch.ones(n, dtype=torch.float64)
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[[0, -1]] = True
    h = torch.zeros(n, dtype=torch.float64)
    h[0] = -50.0
    exact = direct_log_z(P, q, boundary, (h + 50.0)[None])[0] + 50.0  # e^50 scaled out of the direct solve
    seen = []
    sol = solve(P.to(dtype), q.to(dtype), boundary, h.to(dtype), method=method, callback=lambda it, change: seen.append(it))
    assert sol.converged and sol.iterations < 200
    assert seen == list(range(1, len(sol.history) + 1))  # both runs, numbered on
    # float64: the estimate's tol plus a tenth; float32: its tol plus the float32 inputs' own error.
    bound = 1.1 * sol.tol if dtype == torch.float64 else 2 * sol.tol
    assert _relative_error(sol.log_z[0].double(), exact) <= bound
    limited = solve(P.to(dtype), q.to(dtype), boundary, h.to(dtype), method=method, max_iter=30)
    assert limited.iterations <= 30 and not limited.converged


def test_a_row_sum_past_the_tolerance_is_shown_with_the_digits_that_say_so():
    # Off by 1e-7, a hundred times float64's row-sum tolerance 1e-10: shown to 6 digits it read
    # "row 0 sums to 1", which is no reason to refuse it.
    P = torch.tensor([[0.5, 0.5000001], [0.0, 1.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"row 0 sums to 1\.0000000999999998 \(off by 1e-07, more than the torch.float64 tolerance 1e-10\)"):
        solve(P, torch.ones(2, dtype=torch.float64), torch.tensor([False, True]), torch.zeros(2, dtype=torch.float64))


def _two_state_inputs() -> dict:
    """P, q, h and init of a 2-state chain whose state 1 is the exit."""
    return {
        "P": torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64),
        "q": torch.ones(2, dtype=torch.float64),
        "h": torch.zeros(2, dtype=torch.float64),
        "init": torch.tensor([-1.0, 0.0], dtype=torch.float64),
    }


@pytest.mark.parametrize("tracked", ["P", "q", "h", "init"])
def test_an_input_that_requires_grad_is_refused_by_name(tracked):
    # The sweeps write into reused buffers: autograd refused them deep inside, with
    # "mm(): functions with out=... arguments don't support automatic differentiation".
    inputs = _two_state_inputs()
    inputs[tracked].requires_grad_()
    with pytest.raises(ValueError, match=f"^{tracked} requires grad, but the discrete solvers do not differentiate their inputs"):
        solve(inputs["P"], inputs["q"], torch.tensor([False, True]), inputs["h"], init=inputs["init"])


@pytest.mark.parametrize("tracked", ["P", "q", "h", "init"])
def test_an_input_with_a_forward_mode_tangent_is_refused_by_name(tracked):
    # A forward-mode dual reports requires_grad=False, and the sweeps' out= writes refused it deep
    # inside ("Trying to use forward AD with sub_out that does not support it").
    inputs = _two_state_inputs()
    with forward_ad.dual_level():
        inputs[tracked] = forward_ad.make_dual(inputs[tracked], torch.ones_like(inputs[tracked]))
        with pytest.raises(ValueError, match=rf"^{tracked} carries a forward-mode tangent, .* pass its primal \(forward_ad.unpack_dual\({tracked}\).primal\)"):
            solve(inputs["P"], inputs["q"], torch.tensor([False, True]), inputs["h"], init=inputs["init"])


@pytest.mark.parametrize("tracked", ["q", "h", "init"])
def test_an_input_under_vmap_is_refused_with_the_batch_the_solvers_take(tracked):
    # vmap's batched tensors were refused as if they required grad, with advice to detach them.
    inputs = _two_state_inputs()

    def solve_one(value):
        return solve(**{**inputs, tracked: value, "boundary": torch.tensor([False, True])}).log_z

    with pytest.raises(ValueError, match=rf"^{tracked} is under a torch.func transform .* h of shape \(F, \*state_shape\)"):
        torch.vmap(solve_one)(torch.stack([inputs[tracked]] * 3))


def test_batched_fixed_point_judges_each_task_at_its_own_contraction():
    # Three final costs of one problem contract at different rates: the ratio of the batch's
    # largest changes (0.108, the fastest task's) stopped it at 4 sweeps, "converged" at tol 3e-4
    # with an error estimate 2.85e-4 and a true error 6.7e-4 (task 0).
    factors, q, boundary, h = random_problem((3, 4), n_tasks=3, seed=9, q_scale=1.0)
    h = h * torch.tensor([1.0, 3.0, 0.2], dtype=torch.float64)[:, None, None]
    K = KroneckerPassive(factors)
    exact = direct_log_z(K.dense(), q, boundary, h, 0.3)  # |log_z| < 60: float64 round-off only
    sol = solve(K, q, boundary, h, 0.3, tol=3e-4, method="fixed_point", init=None)
    assert sol.converged and _relative_error(sol.log_z, exact) <= 3e-4


def _random_grid(rows, cols, rng):
    """A random walk on a rows × cols grid: 15% blocked cells (self-loop only), random weights on
    staying (present with probability 0.8) and on each open 4-neighbour (0.85)."""
    n = rows * cols
    blocked = rng.random(n) < 0.15
    m = np.zeros((n, n))
    for x in range(n):
        r, c = divmod(x, cols)
        if blocked[x]:
            m[x, x] = 1.0
            continue
        m[x, x] = rng.random() * (rng.random() < 0.8)
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < rows and 0 <= cc < cols and not blocked[rr * cols + cc] and rng.random() < 0.85:
                m[x, rr * cols + cc] = rng.random()
        if m[x].sum() == 0:
            m[x, x] = 1.0
    return torch.tensor(m / m.sum(1, keepdims=True))


def test_newton_from_above_that_cannot_solve_a_step_starts_again_from_below():
    # A 1-row grid of 51 cells times a 7 × 3 grid, walls and blocked cells (unreachable states),
    # q = 50 on a fifth of the states, 3 tasks with 30% of their exits forbidden. From "above",
    # after a step GMRES could not solve, Newton's iterates swung between -1e5 and -1e12 for
    # all of 30 000 operator applications (not converged, 0.74 off); from -inf 39 sweeps.
    rng = np.random.default_rng(2)
    rng.integers(1, 3), rng.random(), rng.integers(20, 140), rng.random(), rng.integers(2, 14), rng.integers(2, 14)
    factors = [GridStencil(_random_grid(1, 51, rng), 1, 51), GridStencil(_random_grid(7, 3, rng), 7, 3)]
    n = 51 * 21
    rng.choice([1.0, 0.05])
    q = rng.random(n) * 3 + (rng.random(n) < 0.2) * float(rng.choice([0, 800, 50]))
    boundary = rng.random(n) < 0.03
    boundary[rng.integers(0, n)] = True
    n_tasks = int(rng.integers(1, 4))
    h = rng.random((n_tasks, n)) * float(rng.choice([5, 1e3, 1e5]))
    h = np.where(rng.random((n_tasks, n)) < 0.3, np.inf, h)
    K = KroneckerPassive(factors)
    q, boundary, h = torch.tensor(q).reshape(51, 21), torch.tensor(boundary).reshape(51, 21), torch.tensor(h).reshape(-1, 51, 21)
    reference = solve(K, q, boundary, h, allow_unreachable=True, init=None, method="fixed_point")
    sol = solve(K, q, boundary, h, allow_unreachable=True, init="above", max_iter=3000)
    assert reference.converged and sol.converged
    # Both within tol 1e-12 relative to 1 + |log_z| of the solution: 3e-12 apart at most.
    assert _relative_error(sol.log_z, reference.log_z) <= 3e-12
    assert bool((torch.isneginf(sol.log_z) == torch.isneginf(reference.log_z)).all())


def test_basis_of_many_tasks_some_at_round_off_converges_to_the_direct_solve():
    # One component per boundary state: some settle at round-off (changes flickering, ratios at
    # or above 1) while others still contract. Judged per task, that read as an infinite error
    # and auto's prediction of the sweeps left took log(0) ("math domain error").
    factors, q, boundary, _ = random_problem((12,), seed=5, q_scale=0.02, boundary_fraction=0.3)
    sol = solve_basis(factors[0], q, boundary)
    exact = direct_log_z(factors[0], q, boundary, boundary_basis_costs(boundary))  # forbidden exits: z = 0
    assert sol.converged and sol.log_z.shape == exact.shape
    # The solver's tolerance 1e-12 relative to 1 + |log_z|, with |log_z| < 40 here.
    assert _relative_error(sol.log_z, exact) <= 1e-10


@pytest.mark.parametrize(("lam", "message"), [("1", "lam must be a finite positive number, got '1'"), (True, "got True"),
                                              (torch.tensor([1.0, 2.0]), r"lam must be one number, got a tensor of shape \(2,\)")])
def test_lam_that_is_not_one_real_number_is_refused(lam, message):
    # "1" was taken by float() and a 2-element tensor failed in torch ('only one element tensors ...').
    P = torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64)
    q, boundary = torch.ones(2, dtype=torch.float64), torch.tensor([False, True])
    with pytest.raises(ValueError, match=message):
        solve(P, q, boundary, torch.zeros(1, 2, dtype=torch.float64), lam)
    assert solve(P, q, boundary, torch.zeros(1, 2, dtype=torch.float64), torch.tensor(2.0)).converged


def test_an_empty_state_space_and_a_basis_of_non_tensors_are_refused():
    # P (0, 0) failed in torch's max() ('Expected reduction dim ...'); solve_basis read q.dtype of a list.
    with pytest.raises(ValueError, match=r"P must be a square \(S, S\) matrix with S >= 1 states, got shape \(0, 0\)"):
        solve(torch.zeros(0, 0, dtype=torch.float64), torch.ones(0, dtype=torch.float64), torch.zeros(0, dtype=torch.bool),
              torch.zeros(1, 0, dtype=torch.float64))
    with pytest.raises(TypeError, match="q must be a torch.Tensor, got list"):
        solve_basis(torch.eye(2, dtype=torch.float64), [1.0, 1.0], torch.tensor([False, True]))


def test_one_unreachable_state_is_named_without_a_count_of_more():
    P = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)  # state 0 never leaves
    with pytest.raises(ValueError, match=r"^interior state 0 of task 0 cannot reach"):
        solve(P, torch.ones(2, dtype=torch.float64), torch.tensor([False, True]), torch.zeros(1, 2, dtype=torch.float64))



def _chain_with_a_far_reward(step_back: float, reward: float, first_cost: float = 0.5) -> tuple:
    """States 0..7, exits 0 (``h = -reward``) and 7 (``h = 0``); each interior state steps back with
    probability ``step_back``, stays with 0.3, else steps on: ``log_z`` falls about 69 nats a state
    from the reward at ``step_back = 1e-30``, to values near 0. State 1 costs ``first_cost``, the
    others 0.5."""
    n = 8
    P = torch.zeros(n, n, dtype=torch.float64)
    P[0, 0] = P[-1, -1] = 1.0
    for i in range(1, n - 1):
        P[i, i - 1], P[i, i], P[i, i + 1] = step_back, 0.3, 0.7 - step_back
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[0] = boundary[-1] = True
    q = torch.full((n,), 0.5, dtype=torch.float64)
    q[1] = first_cost
    h = torch.zeros(1, n, dtype=torch.float64)
    h[0, 0] = -reward
    return P, q, boundary, h


@pytest.mark.parametrize("method", ["auto", "fixed_point", "krylov"])
@pytest.mark.parametrize("case", ["wide", "per_mode", "cancelled"])
def test_float32_floor_charges_the_roundings_its_products_made(method, case):
    # The error floor charged ε|log_z - s| at values near 0 for a shift s at a boundary value far
    # above them, also where no product trusted a sum that far from its shift: float32 products
    # gone to float64 ("wide", values from -1.3 to 231 below a reward of 300: 182 ε) or recomputed
    # from each state's own successors (an exit of reward 1000 that the interior cannot reach: 616
    # ε). Those runs ended unconverged 5e-8 off. What it must still charge: a state whose cost
    # takes a product near 300 down to 0.3 ("cancelled") rounds to ε of 300 (1.1e-6 off at tol
    # 1e-6 with a floor of ε, which said converged).
    tol = 1e-6 if case == "cancelled" else None
    if case == "per_mode":
        P = torch.tensor([[1.0, 0, 0, 0], [0, 0.3, 0.5, 0.2], [0, 0.4, 0.2, 0.4], [0, 0, 0, 1]], dtype=torch.float64)
        q, boundary = torch.full((4,), 0.5, dtype=torch.float64), torch.tensor([True, False, False, True])
        h = torch.tensor([[-1000.0, 0, 0, 0]], dtype=torch.float64)
        exact = direct_log_z(P, q, boundary, h.clamp_min(0))  # exit 0 is unreachable
    else:
        P, q, boundary, h = _chain_with_a_far_reward(1e-30, 300.0, 299.0 if case == "cancelled" else 0.5)
        if case == "cancelled":
            P[1, 0], P[1, 1], P[1, 2] = 0.5, 0.2, 0.3
        exact = direct_log_z(P, q, boundary, h)
    sol = solve(P.float(), q.float(), boundary, h.float(), method=method, tol=tol)
    error = _relative_error(sol.log_z.double()[:, ~boundary], exact[:, ~boundary])
    assert (sol.converged or case == "cancelled") and (not sol.converged or error <= sol.tol), (sol.describe(), error)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_run_from_below_whose_changes_rise_towards_a_reward_does_not_stop_as_stagnated(dtype):
    # A corridor of 100 states drifting (0.9) towards an exit of reward 80: once every state is
    # finite, its changes rise 7.3, 7.4, ... 27 while the reward's value travels back along it,
    # and 20 sweeps without a smaller change stopped the run as a rounding plateau, 71 off.
    n = 100
    P = torch.zeros(n, n, dtype=torch.float64)
    P[0, 0] = P[-1, -1] = 1.0
    idx = torch.arange(1, n - 1)
    P[idx, idx + 1], P[idx, idx - 1] = 0.9, 0.1
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[0] = boundary[-1] = True
    q = torch.ones(n, dtype=torch.float64)
    h = torch.zeros(1, n, dtype=torch.float64)
    h[0, -1] = -80.0
    exact = direct_log_z(P, q, boundary, h)
    sol = solve(P.to(dtype), q.to(dtype), boundary, h.to(dtype), method="fixed_point")
    error = _relative_error(sol.log_z.double(), exact)
    # float64 converges within its tol; float32's own rounding, carried along the corridor, leaves
    # it about 1.3e-5 off, near its tol 1e-5, which its estimate need not resolve.
    if dtype == torch.float64:
        assert sol.converged and error <= sol.tol, (sol.describe(), error)
    assert error <= 3e-5, (sol.describe(), error)


@pytest.mark.parametrize("tracked", ["q", "h"])
@pytest.mark.parametrize("transform", ["grad", "jvp"])
def test_an_input_under_grad_or_jvp_is_refused_by_its_own_name(tracked, transform):
    # Inside a transform of h or q the factors built from P are wrapped too: P was named.
    inputs = _two_state_inputs()

    def solve_one(value):
        return solve(inputs["P"], **{"q": inputs["q"], "h": inputs["h"], tracked: value}, boundary=torch.tensor([False, True])).log_z.sum()

    value = inputs[tracked]
    run = (lambda: torch.func.grad(solve_one)(value)) if transform == "grad" else (lambda: torch.func.jvp(solve_one, (value,), (value,)))
    with pytest.raises(ValueError, match=f"^{tracked} is under a torch.func transform"):
        run()
