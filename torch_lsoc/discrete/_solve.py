"""``solve``: the desirability ``log_z`` of F first-exit tasks in one batched computation."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .._validate import tolerance
from ._fixed_point import FixedPointRun, bellman_update, relative_change
from ._krylov import KrylovRun
from ._problem import FirstExitProblem, make_problem
from ._start import warm_start

METHODS = ("auto", "fixed_point", "krylov")
# auto switches from the fixed point to Krylov when the measured contraction rate predicts more
# than this many further iterations (bench/discrete.py: one GMRES step costs about two sweeps, and
# Krylov needs tens to a few hundred of them where the fixed point needs thousands).
AUTO_SWITCH_ITERATIONS = 150
GMRES_RESTART = 40
# The Krylov basis holds (restart + 1) copies of log_z: cap its memory on large joint spaces.
GMRES_BASIS_BYTES = 1 << 30
# Fixed-point sweeps before the first Newton step: the first policies of a barely settled iterate
# trap probability mass, and their evaluation costs GMRES thousands of steps (measured on 12×12²).
KRYLOV_WARMUP = 30
# auto decides from the contraction measured over this many sweeps after the reachable set has
# settled: the first ratios after a start from -inf overstate it (new paths still arriving).
RATE_SAMPLES = 5
# init="auto" starts from "above" at this many (task, joint state) entries and more: there the
# exact repair of -inf states dominates the early sweeps; below it, and where mixing is slow, the
# start from -inf is as fast or faster (measured, see solve).
AUTO_ABOVE_ENTRIES = 1 << 20
# ... and at any size where every interior q/λ is at least this: the linear operator
# diag(e^{-q/λ}) P then contracts by e^{-1} or more per sweep, so the fixed point mixes fast and
# seldom hands over to Newton (where a start from -inf needs fewer steps; it does where exits lie
# hundreds of nats apart, as log_z then falls by about q/λ a sweep: see solve), while the early sweeps
# from above all take the joint fast path (the paper's subsystem: 38.7 against 46 ms, F = 64 in
# one batch 0.72 against 1.29 s).
AUTO_ABOVE_MIN_Q = 1.0


@dataclass
class Solution:
    """Result of :func:`solve`.

    Attributes:
        log_z: ``(F, S_1..S_k)`` log desirability; ``-inf`` where no finite exit is reachable.
        iterations: fixed-point sweeps plus Krylov operator applications.
        residual: ``max |T(log_z) - log_z| / (1 + |log_z|)`` of the returned ``log_z`` (one
            Bellman step; where the fixed point mixes slowly this does not bound the error),
            computed when first read: the stopping rule does not need it, and on the paper's
            subsystem the extra step is 1 of 13 operator applications.
        error_estimate: the estimated relative error of ``log_z`` in log space that the stopping
            rule used (fixed point: ``Δ ρ̂/(1-ρ̂)`` from the measured contraction ``ρ̂``, the
            largest of the tasks' own; Krylov: the size of the last Newton correction, enlarged
            by ``1/(1 - r)`` where its GMRES solve stopped at relative residual ``r``, and never below the dtype's round-off
            on the problem, ``8 ε`` times the longest expected time to exit: a bound of it from
            the costs, or GMRES's solve for it where that bound would fail ``tol``).
        tol: the tolerance it was judged against.
        converged: ``error_estimate <= tol``. An unconverged solution is returned, not raised:
            check this flag before using ``log_z`` (``describe()`` says how far it got).
        method: the method that produced ``log_z`` ("fixed_point" or "krylov").
        history: the change (fixed point) or correction (Krylov) per iteration.
        problem: the validated problem.
    """

    log_z: Tensor
    iterations: int
    error_estimate: float
    tol: float
    converged: bool
    method: str
    history: list[float] = field(repr=False)
    problem: FirstExitProblem = field(repr=False)
    # How the residual's change is taken (relative_change's may_fall and any_neg_inf): what the solver knew of its iterates.
    change_options: tuple[bool, bool] = field(default=(True, True), repr=False)
    _residual: float | None = field(default=None, init=False, repr=False)

    @property
    def residual(self) -> float:
        if self._residual is None:
            may_fall, any_neg_inf = self.change_options
            change = relative_change(bellman_update(self.problem, self.log_z), self.log_z, may_fall=may_fall, any_neg_inf=any_neg_inf)
            self._residual = float(change.max())
        return self._residual

    @property
    def value(self) -> Tensor:
        """``V = -λ log_z``: ``(F, S_1..S_k)``."""
        return -self.problem.lam * self.log_z

    def describe(self) -> str:
        """How far the solve got, for messages: iterations, method, error estimate against tol."""
        verdict = "<=" if self.converged else ">"
        return (
            f"{self.iterations} iterations ({self.method}), error estimate {self.error_estimate:.3g} {verdict} "
            f"tol {self.tol:.3g}, residual {self.residual:.3g}"
        )


def check_options(method: str = "auto", tol: float | None = None, max_iter: int = 100_000) -> None:
    """Validate :func:`solve`'s options before any work (a caller may check a configuration early)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if tol is not None and (isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not 0 < tol < math.inf):
        raise ValueError(f"tol must be a positive finite number (or None for the dtype's default), got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")


def solve(
    P,
    q: Tensor,
    boundary: Tensor,
    h: Tensor,
    lam: float = 1.0,
    *,
    tol: float | None = None,
    max_iter: int = 100_000,
    method: str = "auto",
    allow_unreachable: bool = False,
    callback: Callable[[int, float], None] | None = None,
    init: Tensor | str | None = "auto",
) -> Solution:
    """Solve ``F`` first-exit LMDPs that differ only in their final cost, batched.

    Args:
        P: ``(S, S)`` row-stochastic tensor (dense or sparse) or a :class:`KroneckerPassive`
            with joint state shape ``(S_1..S_k)``.
        q: ``(S_1..S_k)`` state cost ``>= 0``.
        boundary: ``(S_1..S_k)`` bool mask of absorbing states.
        h: ``(F, S_1..S_k)`` or ``(S_1..S_k)`` final costs; only boundary entries are read;
            ``+inf`` marks a forbidden exit.
        lam: temperature λ.
        tol: relative tolerance in log space (default 1e-12 in float64, 1e-5 in float32).
        max_iter: budget of sweeps (fixed-point iterations plus Krylov operator applications).
        method: "fixed_point", "krylov", or "auto" (fixed point, switching to Krylov when the
            measured contraction predicts a slow fixed point).
        allow_unreachable: accept interior states with no reachable finite exit (``log_z = -inf``)
            instead of raising.
        callback: called as ``callback(iteration, change)`` after every iteration.
        init: ``(F, S_1..S_k)`` or ``(S_1..S_k)`` start ``log_z0`` (finite or ``-inf`` per state,
            e.g. an earlier solution of a nearby problem; lowered to ``"above"``'s bound wherever it
            lies above it, as the solution never does); ``"above"``: every task's largest
            boundary ``-h/λ`` everywhere; ``None``: ``-inf`` everywhere; ``"auto"`` (the default):
            ``"above"`` where ``F`` times the joint states reach :data:`AUTO_ABOVE_ENTRIES` or where
            every interior ``q/λ`` is at least :data:`AUTO_ABOVE_MIN_Q` (fast mixing), else
            ``None``. From above the early sweeps find a finite successor at almost every state,
            so they take the fast joint path instead of the exact per-state repair (4 agents on
            7×7: 28.3 s against 196 s from ``-inf``); from ``-inf`` a Newton phase starts from a
            sub-solution and needs fewer steps (slow mixing on 12×12²: 164 against 357).

    Starts. From ``-inf`` the iterates rise monotonically, and a state that is still ``-inf``
    once no state turns finite any more cannot exit: that is the unreachable-state check. A
    given ``init`` replaces both. The reachable set is computed first, exactly, from the support
    of ``P`` (bool masks; a few passes per step of the longest shortest path to an exit, or none
    where every exit is finite and every factor's support is strongly connected with a self-loop:
    then every state can exit);
    unreachable interior states raise (or, with ``allow_unreachable``, start and stay at
    ``-inf``); boundary states start at ``-h/λ``. Monotonicity then holds only if ``init`` is a
    sub-solution (``T(init) >= init``, e.g. an iterate from ``-inf``) or a super-solution
    (``T(init) <= init``, e.g. ``"above"``: they fall); otherwise they may rise at some states
    and fall at others, and nothing relies on either: the fixed point on the reachable states
    is unique, the change is judged per state, and the error estimate ``Δ ρ̂/(1-ρ̂)`` uses the
    contraction measured on this run (infinite while states still turn finite or ``-inf``).
    Krylov (Newton) steps need no sub-solution to start from: by convexity of ``T`` every
    Newton iterate after the first is one, and they rise from there. That holds in exact
    arithmetic: far above the solution the policy's weight on the exits can underflow, and a
    Newton step is then singular to the dtype. So no Newton iterate is let above ``"above"``'s bound, and where
    Newton stalls from a start other than ``-inf``, the run starts again from ``-inf`` with the
    budget left (``iterations`` and ``history`` count both runs); so does a fixed point from such a
    start that stagnates with its change above round-off (:attr:`FixedPointRun.stuck_above_round_off`).

    Returns:
        a :class:`Solution`; computed on the inputs' device and dtype. It is returned whether or
        not it converged within ``max_iter``: check ``Solution.converged``.
    """
    check_options(method, tol, max_iter)
    problem = make_problem(P, q, boundary, h, lam)
    tol = tolerance("solve", problem.q.dtype) if tol is None else float(tol)
    notify = callback or (lambda it, change: None)

    if isinstance(init, str) and init == "auto":
        init = "above" if problem.log_z_boundary.numel() >= AUTO_ABOVE_ENTRIES or fast_mixing(problem) else None
    start, may_fall = (None, False) if init is None else warm_start(problem, init, allow_unreachable)
    run = FixedPointRun(problem, allow_unreachable, start, may_fall)
    history: list[float] = []  # every round's, in order: the callback numbers its entries
    used = 0  # sweeps and operator applications of the rounds before
    from_below = start is None
    while True:
        switch = _fixed_point_until(run, method, tol, max_iter - used, notify, len(history))
        history += run.history
        used += len(run.history)
        if not switch and not from_below and used < max_iter and run.error_estimate > tol and run.stuck_above_round_off:
            # A start above the solution that the stopping rule cannot follow down (an exit of
            # reward 30 from "above", the default there: 23 sweeps, 5.3 off, not converged; from
            # -inf 59 sweeps, 7e-13): the run starts again from -inf with the budget left.
            run, from_below = FixedPointRun(problem, True), True
            continue
        if not switch:
            return _finish(run.log_z, problem, used, run.error_estimate, tol, "fixed_point", history, run.change_options)
        krylov = _newton(problem, run.log_z, tol, max_iter - used, history, notify, stop_on_stall=not from_below)
        # Never an estimate below what the dtype resolves on this problem (a float32 chain stopped
        # "converged" 6.8e-5 off at tol 1e-5 with its last correction 3.5e-6); where the budget left
        # cannot bound that floor, a run it would have passed is not converged.
        estimate = krylov.error_estimate
        floor = krylov.round_off(tol, max(0, max_iter - used - krylov.matvecs))
        used += krylov.matvecs  # the floor's operator applications included
        if math.isfinite(floor) or estimate <= tol:
            estimate = max(estimate, floor)
        if from_below or not (math.isinf(estimate) and used < max_iter):
            return _finish(krylov.log_z, problem, used, estimate, tol, "krylov", history)
        # Newton stalled from a start above the solution: GMRES could not solve a step, as where
        # the policy's exit weights underflow (I - Π) is singular to the dtype (from "above" with
        # exits 750 nats apart: 32 iterations, 2 000 nats off, not converged; on 51 × 21 states
        # the steps after such a one swung between -1e5 and -1e12 for all of 30 000 operator
        # applications). The iterates from -inf are sub-solutions, whose policies exit: the run
        # starts again from there, with the budget left (its unreachable states were checked already).
        run = FixedPointRun(problem, True)
        from_below = True


def _newton(problem: FirstExitProblem, log_z: Tensor, tol: float, budget: int, history: list[float], notify,
            stop_on_stall: bool = False) -> KrylovRun:
    """Newton steps from the settled iterate ``log_z`` until the error estimate passes ``tol``, ``budget``
    operator applications are spent or the corrections stop shrinking (or, with ``stop_on_stall``, at
    the first step GMRES did not solve or the bound cut: its estimate is infinite); each step's size
    is appended to ``history`` and passed to ``notify``."""
    restart = max(5, min(GMRES_RESTART, GMRES_BASIS_BYTES // (log_z.numel() * log_z.element_size()) - 1))
    krylov = KrylovRun(problem, log_z, restart)
    eps = torch.finfo(problem.q.dtype).eps
    while krylov.error_estimate > tol and krylov.matvecs < budget:
        # Inexact Newton: each step solved only as accurately as the next can use (forcing term
        # = the last step's size); the floor is what GMRES reaches at round-off.
        previous = krylov.history[-1] if krylov.history else 1.0
        rtol = min(1e-2, max(previous, 1e4 * eps))
        size = krylov.step(rtol=rtol, max_matvecs=budget - krylov.matvecs)
        history.append(size)
        notify(len(history), size)
        if len(krylov.history) > 1 and size >= krylov.history[-2] and size < round_off_step(problem.q.dtype):
            break  # small corrections stopped shrinking: round-off level
        if stop_on_stall and math.isinf(krylov.error_estimate):
            break
    return krylov


def _fixed_point_until(run: FixedPointRun, method: str, tol: float, max_iter: int, notify, before: int) -> bool:
    """Sweep ``run`` until its error estimate passes ``tol``, it stagnates or ``max_iter`` sweeps are
    done (``False``), or until Krylov should take over (``True``: ``method`` "krylov", or "auto" where
    the measured contraction predicts a slow fixed point); ``notify`` numbers the sweeps from ``before + 1``."""
    use_krylov = method == "krylov"
    while len(run.history) < max_iter:
        notify(before + len(run.history) + 1, run.step())
        if run.error_estimate <= tol or run.stagnated:
            return False
        if method == "auto" and len(run.ratios) >= RATE_SAMPLES:
            use_krylov = predicted_iterations(run, tol) > AUTO_SWITCH_ITERATIONS
        if use_krylov and run.settled and len(run.history) >= KRYLOV_WARMUP:
            return True
    return False


def fast_mixing(problem: FirstExitProblem) -> bool:
    """Every interior state's ``q/λ`` is at least :data:`AUTO_ABOVE_MIN_Q` (a contraction bound that holds for any ``P``)."""
    least = problem.least_interior_q  # q is finite: inf iff no interior
    return math.isfinite(least) and least / problem.lam >= AUTO_ABOVE_MIN_Q


def predicted_iterations(run: FixedPointRun, tol: float) -> float:
    """Further fixed-point iterations until ``error_estimate <= tol`` at the measured rate."""
    rho = run.rate
    if not run.settled or math.isnan(rho):
        return 0.0
    estimate = run.estimate(rising=False)
    if rho >= 1 or math.isinf(estimate):  # with F > 1 the estimate is per task, the rate the batch's
        return math.inf
    if estimate <= tol:
        return 0.0
    return math.log(tol / estimate) / math.log(rho) if rho > 0 else 0.0


def round_off_step(dtype: torch.dtype) -> float:
    """The Newton correction below which one that stops shrinking is round-off, in ``dtype``.

    Newton's corrections shrink from any start except the first: that step lands on a
    sub-solution, far below from a start above (measured: 0.98, then 21 on 8×8² from "above"), and
    the next ones rise from there. So only small ones that stop shrinking are round-off: below the
    square root of ε (1.5e-8 in float64; 3.5e-4 in float32, where slow chains kept correcting by
    1.4e-5 for 100 000 operator applications under a fixed 1e-8).
    """
    return math.sqrt(torch.finfo(dtype).eps)


def _finish(log_z, problem, iterations, error_estimate, tol, method, history, change_options=(True, True)) -> Solution:
    return Solution(
        log_z=log_z,
        iterations=iterations,
        error_estimate=error_estimate,
        tol=tol,
        converged=error_estimate <= tol,
        method=method,
        history=history,
        problem=problem,
        change_options=change_options,
    )
