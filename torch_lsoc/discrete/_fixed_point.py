"""The paper's iterative solver of the linear Bellman equation, in log space.

``log_z ← -q/λ + log G[Z]`` on the interior, ``-h/λ`` on the boundary, by default from ``-inf``
(so the iterates rise monotonically to the solution and a state turns finite exactly when a
finite exit becomes reachable in that many steps), or from a given start (see :func:`~torch_lsoc.discrete.solve`).
Convergence is judged per state in log space.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from ._linear_sweeps import LinearSweeps
from ._operator import JOINT_STENCIL_BLOCK, NO_PRODUCT, Buffers, ProductRounding, log_passive_apply
from ._problem import FirstExitProblem, format_state
from ._support import successor_in

# Successive-change ratios kept to estimate the contraction rate ρ (their max: conservative).
RATE_WINDOW = 3
# Iterations without a decrease of the change after which the iteration has stagnated at round-off.
STAGNATION = 20
# Changes above this many roundings of the dtype measure contraction, not round-off.
ROUND_OFF_CHANGES = 16
# Elements of one block of the change's passes on CPU: cache-sized, as the joint stencil products'.
CHANGE_BLOCK = JOINT_STENCIL_BLOCK


def bellman_update(problem: FirstExitProblem, log_z: Tensor, buffers: Buffers | None = None) -> Tensor:
    """One application of the log-space Bellman operator ``T``: ``(F, *S) -> (F, *S)``, a new tensor."""
    new = log_passive_apply(log_z, problem.passive, buffers).add_(problem.neg_q_over_lam)
    flat = new.view(new.shape[0], -1)
    flat.index_copy_(1, problem.boundary_index, problem.boundary_log_z)
    return new


def relative_change(new: Tensor, old: Tensor, *, may_fall: bool = True, any_neg_inf: bool = True) -> Tensor:
    """Per task ``max |new - old| / (1 + |new|)``: ``inf`` where a state turned finite or ``-inf``,
    ``0`` where it stayed ``-inf``.

    ``may_fall=False`` and ``any_neg_inf=False`` promise that no finite state of ``old`` is ``-inf``
    in ``new`` and that no state of either is ``-inf``: each skips passes over the whole tensor.
    """
    # This runs every sweep on the whole log_z: on CPU in column blocks of CHANGE_BLOCK elements,
    # so that its 5 passes over a block stay in cache; elsewhere in one block.
    new_flat, old_flat = new.reshape(new.shape[0], -1), old.reshape(old.shape[0], -1)
    n = new_flat.shape[1]
    width = max(1, CHANGE_BLOCK // new_flat.shape[0]) if new.device.type == "cpu" else n
    if width >= n:  # one block (small problems, where each op's overhead is what costs): no scratch views
        out = _block_change(new_flat, old_flat, None, None, any_neg_inf)
    else:
        scratch = new_flat.new_empty(2, new_flat.shape[0], width)
        out = None
        for j in range(0, n, width):
            a, b = new_flat[:, j : j + width], old_flat[:, j : j + width]
            block = _block_change(a, b, scratch[0, :, : a.shape[1]], scratch[1, :, : a.shape[1]], any_neg_inf)
            out = block if out is None else torch.maximum(out, block, out=out)
    if not may_fall:
        return out
    # -inf after a finite value (possible only from a warm start) reads NaN above: a change.
    fell = torch.isneginf(new) & (old > -math.inf)  # old is finite or -inf: one comparison
    return torch.where(fell.flatten(1).any(1), math.inf, out)


def _block_change(a: Tensor, b: Tensor, diff: Tensor | None, denominator: Tensor | None, any_neg_inf: bool) -> Tensor:
    """``max |a - b| / (1 + |a|)`` per row of ``(F, n)`` blocks, into the scratch ``diff`` and
    ``denominator`` (``None``: new tensors)."""
    diff = torch.sub(a, b, out=diff).abs_()
    diff.div_(torch.abs(a, out=denominator).add_(1))
    if any_neg_inf:  # -inf - -inf is NaN: no change; -inf next to a finite value: an infinite one
        torch.nan_to_num_(diff, nan=0.0, posinf=math.inf)
    return diff.amax(1)


def may_fall(problem: FirstExitProblem, start: Tensor) -> bool:
    """Whether a finite state of an iterate from ``start`` may turn ``-inf``: only where some finite
    interior state has no finite successor. Otherwise no finite state ever has only ``-inf``
    successors (by induction over the sweeps), e.g. from ``-inf``, where the iterates only rise,
    or from a start finite on every state that can exit."""
    finite = start > -math.inf
    return bool((problem.interior & finite & ~successor_in(finite, problem.passive)).any())


def raise_if_unreachable(problem: FirstExitProblem, log_z: Tensor) -> None:
    """Raise on an interior state with ``log_z = -inf`` once the reachable set has settled."""
    raise_if_stuck(problem, problem.interior & torch.isneginf(log_z))


def raise_if_stuck(problem: FirstExitProblem, stuck: Tensor) -> None:
    """Raise on the first state of the ``(F, S..)`` mask ``stuck``: interior states that cannot exit."""
    stuck = stuck.flatten(1)
    if bool(stuck.any()):
        task, flat = stuck.nonzero()[0].tolist()
        count = int(stuck.sum())
        raise ValueError(
            f"interior state {format_state(flat, problem.state_shape)}{f' (and {count - 1} more)' if count > 1 else ''} of task {task} "
            "cannot reach any finite-cost exit (log_z = -inf); fix the model or pass allow_unreachable=True"
        )


def shift_rounding(problem: FirstExitProblem, log_z: Tensor, rounding: ProductRounding = NO_PRODUCT,
                   change: float = 0.0) -> float:
    """The rounding of one sweep relative to ``1 + |log_z|``, the solvers' measure: ``ε``, or more
    where some of a task's values lie far above 0 or the products' shift far from the values.

    - Every state's product ``o = log_z + q/λ`` rounds to ``ε |o|`` (and its value to ``ε |log_z|``),
      and these roundings reach every state whose optimal paths pass through it: near ``log_z = 0``,
      many ``ε`` of ``1 + |log_z|`` where a task's values rise far above 0 towards an exit reward.
      Charged as the task's largest ``o`` over ``1 + |log_z|`` (a 200-state corridor towards a
      reward of 100: 4.0e-5 off where only each product's own roundings were charged, which said
      converged at tol 1e-5).
    - The products' arguments ``log_z - s`` and logs round to ``ε_p |log_z - s|`` for their shift
      ``s`` (each task's max, ``rounding.below_max`` lower; ``ε_p`` the products' rounding unit),
      which near 0 is many ``ε`` (float32's 80-nat headroom: 36-55 measured), but never more than
      ``ε_p`` times the product's reach: a sum further from its shift is not trusted but
      recomputed from its own successors (a float32 chain whose best exit at ``-h/λ = 1000`` is
      unreachable: 616 ``ε`` charged at values near 0 that no product shifted by 1000, and the run
      ended unconverged 3.1e-8 off).

    Both peak over a task's finite interior states at the values nearest 0 on either side. A
    task's max is its largest boundary value (the iterates stay below it, and so do their products),
    so where no shift lies above 0 (costs ≥ 0) nothing is read: ``|log_z - s| ≤ |log_z|``, and a
    state's optimal paths pass through values nearer 0 than its own. Nor where the bound
    ``max(ε max(1, s), ε_p min(1 + |s|, reach))`` is below a hundredth of the sweep's ``change``,
    which it then barely moves.
    """
    eps = torch.finfo(log_z.dtype).eps
    eps_products = eps if rounding.eps is None else rounding.eps
    shift = problem.largest_boundary_log_z.reshape(-1).to(log_z.dtype) - rounding.below_max
    tops = problem.largest_boundary_log_z.tolist()
    if not bool(torch.as_tensor(rounding.below_max).any()) and max(tops) <= 0:
        return eps
    bound = max(eps * max(1.0, *tops), eps_products * min(1 + float(shift.abs().amax()), rounding.reach))
    if bound <= 0.01 * change:
        return bound
    finite = problem.interior & torch.isfinite(log_z)
    values = log_z.masked_fill(~finite, -math.inf).flatten(1)
    products = values.sub(problem.neg_q_over_lam.reshape(-1)).amax(1).clamp_min_(0)
    above = torch.full_like(shift, math.inf)  # the least value >= 0: none where no boundary value is above 0
    if max(tops) > 0:
        above = values.masked_fill(values < 0, math.inf).amin(1)
        values.masked_fill_(values > 0, -math.inf)
    nearest = torch.stack((values.amax(1), above))  # (2, F): the largest value <= 0, the least >= 0
    scale = nearest.abs().add_(1)
    inherited = products.div(scale)  # no such value: 0
    shifted = (nearest - shift).abs_().clamp_max_(rounding.reach).div_(scale).nan_to_num_(nan=0.0)  # none: inf/inf
    return max(eps * max(1.0, float(inherited.amax())), eps_products * float(shifted.amax()))


def measures_contraction(a: float, b: float, eps: float) -> bool:
    """Whether the ratio ``b/a`` of two successive changes measures the contraction, not their
    rounding: each change is a multiple of about ``ε`` (relative to ``1 + |log_z|``), so the ratio is
    off by up to about ``2ε/b`` of itself, which moves the estimate ``Δ ρ̂/(1 - ρ̂)`` by
    ``2ε / (b (1 - ρ̂))`` of itself: a tenth at most. Changes of a few dozen ``ε`` alternate between
    ratios of 1 and ``(k-1)/k`` (measured: 0.9875 for a true 0.991, which stopped a run at 1.4× its tol)."""
    return b > 0 and 20 * eps <= b * abs(1 - b / a)


def _add_ratio(ratios: list[float], trusted: list[float], a: float, b: float, eps: float) -> None:
    ratios.append(b / a)
    if measures_contraction(a, b, eps):
        trusted.append(b / a)


def _trusted_rate(trusted: list[float], least: int = 3) -> float:
    """The max of the last few ratios that measure contraction; NaN with fewer than ``least`` (≥ 1)."""
    return max(trusted[-RATE_WINDOW:]) if len(trusted) >= least else math.nan


def _rate(ratios: list[float], trusted: list[float]) -> float:
    """The larger of :func:`_trusted_rate` and the last few ``ratios`` below 1: the recent ratios
    can be larger than every trusted one (float32, whose changes near its tol are a few dozen
    roundings: trusted 0.27-0.40 from larger changes, the last three 0.56-0.68), and trusted ones
    from earlier sweeps larger than the recent (changes of a few dozen roundings alternate between
    1, which says nothing there, and ``(k-1)/k``). NaN until 3 ratios are trusted: before that the
    ratios at hand can be the changes' rounding (float32 with a true rate 1 - 1e-4 read 0.63 from
    two of them and stopped 7e-4 off), a start's first drop, or a fast state's decay in front of a
    slow state's smaller change (two ratios of 0.27 stopped a run 6.5× its tol off, where the third
    showed the slow state's 0.89; 3 instead of 2 took 0.02 % more sweeps over 1 907 random float64
    solves and 0.2 % over 1 643 float32 ones, and cut the float32 ones that stopped above their tol
    from 25 to 21). More ratios do not rule it out: a slow state that stays hidden longer is not seen.
    """
    rho = _trusted_rate(trusted)
    return rho if math.isnan(rho) else max([rho, *(r for r in ratios[-RATE_WINDOW:] if r < 1)])


def _rising_rate(trusted: list[float], rho: float) -> float:
    """``rho``, or more where the last 3 trusted ratios still rise: a slower mode taking over, whose
    ratios approach its rate with a gap that shrinks geometrically (by the ratio of the two modes'
    rates a sweep, for two modes), so Aitken's extrapolation ``r₃ + (r₃ - r₂) θ/(1 - θ)``,
    ``θ = (r₃ - r₂)/(r₂ - r₁)``, reads the rate they are heading for; NaN (not known yet) where the
    gap does not shrink (``θ ≥ 1``). A float32 chain whose ratios rose 0.37, 0.43, 0.49, 0.56 stopped
    3.4× its tol off at the max of them; they were heading for 0.95."""
    last = trusted[-RATE_WINDOW:]
    if math.isnan(rho) or len(last) < 3 or not last[0] < last[1] < last[2]:
        return rho
    theta = (last[2] - last[1]) / (last[1] - last[0])
    if theta >= 1:
        return math.nan
    return max(rho, min(1.0, last[2] + (last[2] - last[1]) * theta / (1 - theta)))


def _estimate(delta: float, ratios: list[float], trusted: list[float], batch_rate: float, quiet_rate, floor: float,
              rising: bool = True) -> float:
    """``(Δ + floor) ρ̂/(1 - ρ̂)`` of one series of changes (see :attr:`FixedPointRun.error_estimate`).

    A change at round-off (a few ``floor``), whose ratios flicker there, takes the rate measured
    above it: the larger of the series' own trusted ratios (else ``batch_rate``, the
    batch's: a task of ``F > 1`` that settled at once) and ``quiet_rate()``, the batch's last ratios of
    changes above round-off (trusted ratios can all date from a fast start: float32 with a true rate
    1 - 1e-4 kept 0.87 from its first sweeps and read 1.5e-4 off as converged). Where neither was
    measured (a start within round-off of the solution) the estimate is the change itself, 0 for 0.
    ``rising``: with :func:`_rising_rate` above round-off.
    """
    if delta <= ROUND_OFF_CHANGES * floor:  # its own ratios are rounding there, above 1 or below
        own = _trusted_rate(trusted, least=1)  # one will do here: a run can settle after a single one (0.5, 0.33, 0)
        measured = [r for r in (batch_rate if math.isnan(own) else own, quiet_rate()) if not math.isnan(r)]
        if not measured:  # a start within round-off of the solution: at least the change itself
            return 0.0 if delta == 0 else delta + floor
        rho = max(measured)
    else:
        rho = _rate(ratios, trusted)
        rho = _rising_rate(trusted, rho) if rising else rho
    if math.isnan(rho) or rho >= 1:
        return math.inf
    return (delta + floor) * rho / (1 - rho)


class FixedPointRun:
    """Iterates ``T`` and keeps the bookkeeping (history, rate estimate, error estimate)."""

    def __init__(self, problem: FirstExitProblem, allow_unreachable: bool, init: Tensor | None = None,
                 init_may_fall: bool | None = None):
        self.problem = problem
        self.allow_unreachable = allow_unreachable
        # A given start has had its unreachable states checked and set to -inf already.
        self.checked = init is not None
        self.log_z = problem.log_z_boundary.clone() if init is None else init
        # Settled once, so that every sweep's change takes no pass it does not need
        # (``init_may_fall``: known already, e.g. from the warm start).
        self.may_fall = init is not None and (may_fall(problem, init) if init_may_fall is None else init_may_fall)
        self.any_neg_inf = init is None or self.may_fall or bool(torch.isneginf(init).any())
        self.from_below = init is None  # from -inf: the iterates only rise
        self.buffers = Buffers()
        # Sweeps in linear space where they are exact (see _linear_sweeps), until they cannot be trusted.
        self.linear = LinearSweeps.start(problem, self.log_z, self.buffers, self.any_neg_inf)
        self.history: list[float] = []
        self.ratios: list[float] = []
        self.trusted_ratios: list[float] = []  # those of ``ratios`` that measure contraction
        # Per task, where F > 1: the tasks contract at their own rates, and the ratio of the largest
        # changes is the fast task's while the slow one's smaller change is what remains (F = 3:
        # "converged" at tol 5e-6 on the rate 0.32 of the task with the largest change, 6.3e-6
        # off in a task contracting at 0.59).
        self.task_changes: list[float] = []  # the last sweep's
        self.task_ratios: list[list[float]] = []  # per task, as ``ratios``
        self.task_trusted: list[list[float]] = []  # per task, as ``trusted_ratios``
        self.settled = False  # the set of finite states has stopped growing
        self.best, self.since_best = math.inf, 0
        self._floor = (-1, math.nan)  # (sweeps, shift_rounding) of the last estimate

    @property
    def rate(self) -> float:
        """Estimated contraction rate ρ̂ of the change (:func:`_rate`), or where fewer than 3 ratios
        measure contraction yet the max of its last few ratios: what ``auto`` predicts the sweeps
        left from (a slow float32 run whose ratios are never trusted still hands over to Newton)."""
        rho = _rate(self.ratios, self.trusted_ratios)
        return max(self.ratios[-RATE_WINDOW:]) if math.isnan(rho) and len(self.ratios) >= 2 else rho

    @property
    def error_estimate(self) -> float:
        """:meth:`estimate`: the one the run stops on."""
        return self.estimate()

    def estimate(self, rising: bool = True) -> float:
        """``(Δ + ε) ρ̂/(1 - ρ̂)``: the distance to the fixed point if the change keeps contracting at ρ̂
        (with ``F > 1`` tasks, each task's own change at its own rate, and the largest of them).

        The change is computed to about a rounding ``ε`` of the dtype (hence ``+ ε``): there, and
        where it is exactly 0, the iterate is a fixed point of the rounded sweep, which can lie ``ε`` per sweep,
        accumulated at the contraction measured above round-off, from the true one (float32 with
        ρ̃ ≈ 1 - 1e-4: 1.3e-4 off with the change 0). A product whose logs round beyond the dtype's
        own (float32's headroom), or a task whose values rise far above 0, adds its rounding per
        sweep (:func:`shift_rounding`). With no contraction measured and the
        change 0 (e.g. from the solution itself) it is 0. ``rising=False``: without
        :func:`_rising_rate`, which ``auto`` predicts the sweeps left from (a rate not known yet would
        hand every such run to Newton, whose float32 floor then kept 31 of them from converging).
        """
        if not self.settled or not self.history:
            return math.inf
        floor = self.floor
        batch = _trusted_rate(self.trusted_ratios, least=1)  # what a change at round-off falls back on
        quiet = functools.partial(self._quiet_rate, floor)  # read only for a change at round-off
        if self.task_changes:
            return max(_estimate(delta, ratios, trusted, batch, quiet, floor, rising)
                       for delta, ratios, trusted in zip(self.task_changes, self.task_ratios, self.task_trusted, strict=True))
        return _estimate(self.history[-1], self.ratios, self.trusted_ratios, batch, quiet, floor, rising)

    @property
    def floor(self) -> float:
        """:func:`shift_rounding` of the last sweep, taken once per sweep (it may read the whole iterate)."""
        if self._floor[0] != len(self.history):
            self._floor = (len(self.history), shift_rounding(self.problem, self.log_z, self.buffers.rounding, self.history[-1]))
        return self._floor[1]

    def _quiet_rate(self, floor: float) -> float:
        """The max of the last few ratios of the changes above round-off (``ROUND_OFF_CHANGES``
        floors, and at most 1); NaN with fewer than 2."""
        above, kept = ROUND_OFF_CHANGES * floor, []
        for n in range(len(self.history) - 1, 0, -1):  # from the latest back: a long run reads only as far as it needs
            a, b = self.history[n - 1], self.history[n]
            if above < a <= 1 and b > above:
                kept.append(b / a)
                if len(kept) == RATE_WINDOW:
                    break
        return max(kept) if len(kept) >= 2 else math.nan

    @property
    def stagnated(self) -> bool:
        return self.since_best >= STAGNATION

    @property
    def stuck_above_round_off(self) -> bool:
        """Stagnated with its change above round-off (``ROUND_OFF_CHANGES`` floors): no rounding
        plateau, but a start that the change relative to ``1 + |log_z|`` leaves without a new
        best, e.g. from ``"above"`` with an exit of reward ``R`` (``-h/λ = R``): the iterates fall
        about ``q/λ`` a sweep towards values near 0, and the relative change grows while they do."""
        return self.stagnated and self.history[-1] > ROUND_OFF_CHANGES * self.floor

    @property
    def change_options(self) -> tuple[bool, bool]:
        """:func:`relative_change`'s ``may_fall`` and ``any_neg_inf`` for this run's iterates (and so for ``T`` of its last one)."""
        return self.may_fall, self.any_neg_inf

    def change(self, new: Tensor, old: Tensor) -> Tensor:
        """:func:`relative_change` with what this run knows of its iterates."""
        return relative_change(new, old, may_fall=self.may_fall, any_neg_inf=self.any_neg_inf)

    def step(self) -> float:
        new = None if self.linear is None else self.linear.step()
        if new is None:
            self.linear = None
            new = bellman_update(self.problem, self.log_z, self.buffers)
        per_task = self.change(new, self.log_z)
        changes = per_task.tolist() if per_task.numel() > 1 else None
        delta = max(changes) if changes is not None else float(per_task.max())
        self.buffers.give(self.log_z)
        self.log_z = new
        if not self.settled and math.isfinite(delta):
            self.settled = True
            if not (self.allow_unreachable or self.checked):
                raise_if_unreachable(self.problem, new)
        # A ratio measures contraction only once the change is below 1 (every state within 1 + |log_z|
        # of its last value): the first ratio after a start far below, e.g. 0.93 / 3415, made a rate
        # of 3e-4 that stopped a float32 run 6e-4 off after 3 sweeps.
        eps = torch.finfo(new.dtype).eps
        if self.settled and self.history and 0 < self.history[-1] <= 1:
            _add_ratio(self.ratios, self.trusted_ratios, self.history[-1], delta, eps)
        if changes is not None:
            if not self.task_changes:
                self.task_ratios, self.task_trusted = [[] for _ in changes], [[] for _ in changes]
            elif self.settled:
                for ratios, trusted, a, b in zip(self.task_ratios, self.task_trusted, self.task_changes, changes, strict=True):
                    if 0 < a <= 1:
                        _add_ratio(ratios, trusted, a, b, eps)
            self.task_changes = changes
        self.history.append(delta)
        if delta < self.best:
            self.best, self.since_best = delta, 0
        elif math.isfinite(delta) and (delta <= 1 or not self.from_below):
            # Not while states still turn finite: that takes as many sweeps as the longest path to
            # an exit. Nor, from -inf, where the iterates only rise, while some state still moves by
            # more than 1 + |log_z|: no rounding plateau, but an exit's reward on its way (a corridor
            # of 100 states: changes 7.3, 7.4, ... 27, "stagnated" after 70 sweeps 71 off). Below
            # that, 20 sweeps without a smaller change stop it: a float32 corridor of 252 states
            # whose changes wandered between 0.2 and 0.35 went on to a change of 0 after 1 238
            # sweeps and said converged 3.3× its tol off (its rounding carried along paths of
            # about 1 000 steps, against 1/(1 - ρ̂) = 38).
            self.since_best += 1
        return delta
