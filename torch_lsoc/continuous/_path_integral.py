"""Path-integral estimation of ``log Z^f`` and ``u^f`` for ``F`` tasks from one batch of rollouts.

``S̃ = ∫ q dt + h^f(x_T) + ∫ ½ûᵀRû dt + ∫ ûᵀRσ dw`` (Girsanov, using ``λR⁻¹ = σσᵀ``),
``log Ẑ^f = logsumexp_k(−S̃/λ) − log K``, weights ``softmax_k(−S̃/λ)``, and the control plan
``U^f_t = Σ_k w^f_k v_{k,t}`` with ``v = û + σ Δw/dt``; its first step is ``u^f``.
Shapes: ``F`` tasks, ``B`` start states, ``K`` rollouts, ``T`` steps.
"""

from __future__ import annotations

import itertools
import math
import types

import torch
from torch import Tensor
from torch.autograd import forward_ad

from .._validate import (
    check_compatible,
    check_dtype,
    check_finite,
    check_positive_float,
    check_positive_int,
    check_state_size,
)
from ._costs import check_running_cost
from ._dynamics import ControlAffineSDE
from ._estimate import DesirabilityEstimate
from ._final_costs import ComposedFinalCost
from ._noise import ControlNoise
from ._rollout import Proposal, Rollouts, rollout_draws, rollouts_from_noise, sample_rollouts

_COMPILED_COPIES = itertools.count()  # names the compiled copies of _estimate_from_noise, one per estimator


def path_integral_estimate(rollouts: Rollouts, final_cost, lam: float) -> DesirabilityEstimate:
    """Every task's estimate from shared rollouts; only ``h^f`` differs between tasks.

    Args:
        rollouts: ``K`` rollouts from ``*B`` start states.
        final_cost: ``h: (*B, K, nx) -> (F, *B, K)``.
        lam: temperature ``λ > 0``: the rollouts' noise's (another is refused).
    Returns:
        ``log_z (F, *B)``, ``control (F, *B, nu)``, ``ess (F, *B)``,
        ``control_sequence (F, T, *B, nu)``, ``log_sample_weights (F, *B, K)``. Where every
        rollout has infinite cost (``log_z = -inf``: no sample says which way is better) the
        weights are uniform, so the control is the rollouts' mean, and the ESS is 0.
    """
    lam = check_positive_float("lam", lam)
    if rollouts.lam is not None and lam != rollouts.lam:
        # R = λ(σσᵀ)⁻¹ in the Girsanov term and the weights e^{-S/λ} belong to one λ: at another,
        # the estimate is of no LSOC problem (and wrong by the likelihood ratio under a proposal).
        raise ValueError(f"lam = {lam} but the rollouts were drawn with noise of lam = {rollouts.lam}: estimate at the noise's lam")
    return _weighted_estimate(rollouts, final_cost, lam)


def _weighted_estimate(rollouts: Rollouts, final_cost, lam: float) -> DesirabilityEstimate:
    """:func:`path_integral_estimate` past its checks of ``lam``: what a compile trace runs, where a
    check of a float that has become a symbol would split the compiled graph."""
    # -(S)/λ as S/(-λ) in place (the same numbers: negation is exact).
    log_w = torch.add(rollouts.running_cost + rollouts.girsanov_cost, final_cost(rollouts.final_states)).div_(-lam)
    K = log_w.shape[-1]
    log_norm = torch.logsumexp(log_w, dim=-1)
    unreachable = torch.isneginf(log_norm).unsqueeze(-1)
    log_sample_weights = torch.where(unreachable, -math.log(K), log_w - log_norm.unsqueeze(-1))
    weights = log_sample_weights.exp()
    sequence = _weighted_controls(weights, rollouts.controls)
    # ESS = (Σ e^l)² / Σ e^{2l} = 1 / Σ w² of the normalised weights (effective_sample_size, from the w at hand).
    ess = torch.where(unreachable.squeeze(-1), 0.0, 1.0 / (weights * weights).sum(-1))
    return DesirabilityEstimate(
        log_z=log_norm - math.log(K),
        control=sequence[:, 0],
        ess=ess,
        control_sequence=sequence,
        log_sample_weights=log_sample_weights,
    )


def _estimate_from_noise(dynamics: ControlAffineSDE, noise: ControlNoise, final_cost, running_cost, x: Tensor, z: Tensor,
                         dt: float, t0: float, proposal: Tensor | None) -> tuple[Tensor, ...]:
    """The estimate's fields from the rollouts of draws ``z``: what ``compile=True`` compiles."""
    rollouts = rollouts_from_noise(dynamics, noise, x, z, dt=dt, t0=t0, proposal=proposal, running_cost=running_cost)
    e = _weighted_estimate(rollouts, final_cost, noise.lam)  # the rollouts' own λ: checked at construction
    return e.log_z, e.control, e.ess, e.control_sequence, e.log_sample_weights


def _weighted_controls(weights: Tensor, controls: Tensor) -> Tensor:
    """``Σ_k w^f_k v_{k,t}``: ``weights (F, *B, K)``, ``controls (T, *B, K, nu)`` -> ``(F, T, *B, nu)``.

    From one start state (the receding-horizon case) it is one batched matmul over the steps with
    the weights broadcast, which reads the controls where they lie; einsum would first copy them
    into a ``K``-major layout.
    """
    n_tasks, batch, K = weights.shape[0], weights.shape[1:-1], weights.shape[-1]
    T, nu = controls.shape[0], controls.shape[-1]
    if math.prod(batch) == 1:
        per_step = torch.bmm(weights.reshape(1, n_tasks, K).expand(T, n_tasks, K), controls.reshape(T, K, nu))
        return per_step.transpose(0, 1).reshape(n_tasks, T, *batch, nu)
    return torch.einsum("fbk,tbkn->ftbn", weights.reshape(n_tasks, -1, K), controls.reshape(T, -1, K, nu)).reshape(
        n_tasks, T, *batch, nu)


class PathIntegralEstimator:
    """Sampled desirability of ``F`` tasks of one (sub)system: a :class:`DesirabilityModel`.

    Args:
        dynamics: the controller's model ``dx = f dt + B(u dt + σ dw)``.
        noise: its model noise ``σ`` and ``λ`` (``R = λ(σσᵀ)⁻¹``).
        final_cost: ``h: (*B, nx) -> (F, *B)``, e.g. :class:`~._final_costs.DistanceFinalCost`.
        horizon: steps ``T`` per rollout; dt: step; n_rollouts: ``K``.
        running_cost: ``q(x, t): (*B, nx) -> (*B,)`` shared by the tasks, or ``None``.
        generator: the source of all rollout noise (``None``: torch's global generator).
        allow_unreachable: accept states from which every rollout has infinite cost
            (``log Ẑ = -inf``) instead of raising; :func:`path_integral_estimate` says what the
            estimate is there.
        compile: run :meth:`estimate` (and so a controller's update) after the noise is drawn as
            one ``torch.compile``d function: the rollouts, costs and weights fused into a few
            loops (the same estimate to rounding). It compiles at the first call for each batch
            shape of ``x`` (seconds; a C++ compiler is needed on CPU), so it pays off over many
            updates. Shorter horizons than the estimator's (a window that shrinks towards a
            ``final_time``), feedback proposals, forward-mode duals and :meth:`sample` run eagerly;
            past torch's limit of compiled variants (``torch._dynamo.config.recompile_limit``, per
            estimator) so does the rest. A cost that turns the time into a Python number (an index
            into a table of references) compiles once per time until that limit.

    Raises:
        ValueError / TypeError: on a non-positive horizon, dt or ``K``, mismatched dimensions, or
        mixed dtypes/devices among the parts.
    """

    def __init__(self, dynamics: ControlAffineSDE, noise: ControlNoise, final_cost, *, horizon: int, dt: float,
                 n_rollouts: int, running_cost=None, generator: torch.Generator | None = None,
                 allow_unreachable: bool = False, compile: bool = False):
        self.horizon = check_positive_int("horizon", horizon)
        self.dt = check_positive_float("dt", dt)
        self.n_rollouts = check_positive_int("n_rollouts", n_rollouts)
        if noise.nu != dynamics.nu:
            raise ValueError(f"noise has nu = {noise.nu} control channels but dynamics has nu = {dynamics.nu}")
        for name, cost in (("final_cost", final_cost), ("running_cost", running_cost)):
            if getattr(cost, "nx", dynamics.nx) != dynamics.nx:
                raise ValueError(f"{name} acts on nx = {cost.nx} states but dynamics has nx = {dynamics.nx}")
        check_compatible(noise=noise, dynamics=dynamics, final_cost=final_cost, running_cost=running_cost)
        # Composed at another temperature, its path integral is some other task's, not the composite's.
        if isinstance(final_cost, ComposedFinalCost) and final_cost.lam != noise.lam:
            raise ValueError(f"final_cost is composed at lam = {final_cost.lam}, but the noise's lam is {noise.lam}: compose it at the controller's lam")
        self.dynamics, self.noise, self.final_cost, self.running_cost = dynamics, noise, final_cost, running_cost
        self.generator = generator
        self.allow_unreachable = bool(allow_unreachable)
        self.compile = bool(compile)
        self._compiled = None  # built at the first compiled estimate: nothing compiles on construction or import
        self.nx, self.nu = dynamics.nx, dynamics.nu
        self._check_cost_shapes()

    def _check_cost_shapes(self) -> None:
        """Evaluate the costs once on two probe states: ``h`` must give ``(F, 2)`` and ``q`` ``(2,)``.
        ``F`` is the final cost's ``n_tasks``, or for a plain callable what the probe gives."""
        probe = self.noise.sigma.new_ones(2, self.nx)
        h = self.final_cost(probe)
        self.n_tasks = getattr(self.final_cost, "n_tasks", None)
        if self.n_tasks is None:
            if not isinstance(h, Tensor) or h.ndim != 2 or h.shape[0] < 1:
                found = tuple(h.shape) if isinstance(h, Tensor) else type(h).__name__
                raise ValueError(f"final_cost must map (*B, nx) to (F, *B) = (F, 2) on a (2, {self.nx}) probe, got {found}")
            self.n_tasks = h.shape[0]
        if h.shape != (self.n_tasks, 2):
            raise ValueError(f"final_cost must map (*B, nx) to (F, *B) = ({self.n_tasks}, 2) on a (2, {self.nx}) probe, got {tuple(h.shape)}")
        check_running_cost("running_cost", self.running_cost, probe)

    def check_state(self, x: Tensor) -> None:
        """``x`` must be a finite ``(*B, nx)`` tensor of the noise's dtype and device."""
        check_dtype("x", x)
        check_state_size(x, self.nx)
        check_compatible(noise=self.noise.sigma, x=x)  # the noise's tensors share sigma's dtype and device
        check_finite("x (state)", x)

    @staticmethod
    def check_time(t) -> float:
        """``t`` as a finite float (a time-dependent cost would turn NaN or ``inf`` into NaN costs)."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be a finite time, got {t}")
        return t

    def check_horizon(self, horizon: int | None) -> int:
        """The horizon of one call: the estimator's, or a shorter one (e.g. near a fixed final time)."""
        if horizon is None:
            return self.horizon
        horizon = check_positive_int("horizon", horizon)
        if horizon > self.horizon:
            raise ValueError(f"horizon {horizon} exceeds the estimator's horizon {self.horizon}")
        return horizon

    def check_proposal(self, x: Tensor, proposal: Proposal, horizon: int) -> None:
        if proposal is None or callable(proposal):
            return
        if not isinstance(proposal, Tensor):
            raise TypeError(f"proposal must be None, a tensor (T, nu) / (T, *B, nu) or a callable, got {type(proposal).__name__}")
        expected, batched = (horizon, self.nu), (horizon, *x.shape[:-1], self.nu)
        if proposal.shape != expected and proposal.shape != batched:
            raise ValueError(
                f"proposal must have shape (T, nu) = {expected} or (T, *B, nu) = {batched}, "
                f"got {tuple(proposal.shape)}"
            )
        check_compatible(x=x, proposal=proposal)
        check_finite("proposal", proposal)

    def sample(self, x: Tensor, t: float = 0.0, proposal: Proposal = None, store_states: bool = False,
               horizon: int | None = None) -> Rollouts:
        """``K`` rollouts from each state ``x (*B, nx)`` at time ``t`` under ``proposal``.

        ``horizon`` (at most the estimator's) shortens this call's rollouts, e.g. to end at a fixed final time.
        """
        return self._sample(x, t, proposal, store_states, horizon, check_proposal=True)

    def _sample(self, x: Tensor, t: float, proposal: Proposal, store_states: bool, horizon: int | None,
                check_proposal: bool) -> Rollouts:  # fmt: skip
        horizon, t = self._checked(x, t, proposal, horizon, check_proposal)
        return sample_rollouts(
            self.dynamics, self.noise, x, dt=self.dt, horizon=horizon, n_rollouts=self.n_rollouts,
            t0=t, proposal=proposal, running_cost=self.running_cost, generator=self.generator,
            store_states=store_states,
        )

    def _checked(self, x: Tensor, t: float, proposal: Proposal, horizon: int | None, check_proposal: bool) -> tuple[int, float]:
        """The window's horizon and start time, once ``x`` (and the proposal, if asked) are checked."""
        horizon, t = self.check_horizon(horizon), self.check_time(t)
        self.check_state(x)
        if check_proposal:
            self.check_proposal(x, proposal, horizon)
        return horizon, t

    def estimate(self, x: Tensor, t: float = 0.0, proposal: Proposal = None, horizon: int | None = None) -> DesirabilityEstimate:
        """All ``F`` tasks' ``log Ẑ``, ``u``, ESS and plan at ``x (*B, nx)``, from one shared batch of rollouts.

        Raises ``ValueError`` naming the task and state where ``log Ẑ`` is NaN (a cost or a feedback
        proposal returned NaN), ``+inf`` (a cost returned ``-inf``), or ``-inf`` (every rollout has infinite cost)
        unless ``allow_unreachable``; and on a time ``t`` that is not finite.
        """
        return self._estimate(x, t, proposal, horizon, check_proposal=True)

    def _estimate(self, x: Tensor, t: float, proposal: Proposal, horizon: int | None, check_proposal: bool) -> DesirabilityEstimate:
        """:meth:`estimate`; ``check_proposal=False`` for a plan the caller made from this estimator's
        own estimates (a receding-horizon controller's warm start: its shape and finiteness hold)."""
        # Only the estimator's own horizon compiles: a window shrinking towards a final time would
        # compile anew at every step.
        # Forward mode runs eagerly: a compiled graph drops the duals' tangents.
        if (self.compile and not callable(proposal) and (horizon is None or horizon == self.horizon)
                and forward_ad._current_level < 0):
            estimate = self._compiled_estimate(x, t, proposal, horizon, check_proposal)
        else:
            rollouts = self._sample(x, t, proposal, False, horizon, check_proposal)
            estimate = path_integral_estimate(rollouts, self.final_cost, self.noise.lam)
        self._check_log_z(estimate.log_z)
        return estimate

    def _compiled_estimate(self, x: Tensor, t: float, proposal: Tensor | None, horizon: int | None,
                           check_proposal: bool) -> DesirabilityEstimate:
        """:meth:`_estimate` with the noise drawn here and the rest compiled (``compile=True``)."""
        horizon, t = self._checked(x, t, proposal, horizon, check_proposal)
        check_positive_float("lam", self.noise.lam)  # eagerly: the trace takes λ as given
        z = rollout_draws(x, horizon, self.n_rollouts, self.nu, self.generator)
        if self._compiled is None:
            # A copy of the function with a code object and a name of its own: torch keeps its
            # compiled variants (and its limit on them) per code object, and what it has seen vary
            # (the shapes and floats it then compiles as symbols) per file, line and name, so
            # estimators of other shapes or λ neither share the limit nor turn each other's shapes
            # dynamic (which compiled slower code: 2.3 against 1.5 ms). The first call compiles for
            # static shapes and time; the next at another time once more, with the time as a symbol.
            name = f"{_estimate_from_noise.__name__}_{next(_COMPILED_COPIES)}"
            code = _estimate_from_noise.__code__.replace(co_name=name, co_qualname=name)
            self._compiled = torch.compile(types.FunctionType(code, _estimate_from_noise.__globals__, name))
        fields = self._compiled(self.dynamics, self.noise, self.final_cost, self.running_cost, x, z, self.dt, t, proposal)
        return DesirabilityEstimate(*fields)

    def __getstate__(self) -> dict:
        """Without the compiled function (which does not pickle): a copy compiles again at its first estimate."""
        return {**self.__dict__, "_compiled": None}

    def _check_log_z(self, log_z: Tensor) -> None:
        """``log_z (F, *B)``: NaN and ``+inf`` are errors; ``-inf`` one unless ``allow_unreachable``."""
        if bool(torch.isfinite(log_z).all()):  # one pass and one sync in the usual case
            return
        nan, unbounded, unreachable = torch.isnan(log_z), torch.isposinf(log_z), torch.isneginf(log_z)
        if bool(nan.any()):
            raise ValueError(f"log Ẑ is NaN for {_where(nan)}: a running or final cost, or a feedback proposal, returned NaN on a rollout")
        if bool(unbounded.any()):
            raise ValueError(
                f"log Ẑ is +inf for {_where(unbounded)}: a running or final cost returned -inf on a rollout "
                "(costs may be +inf, never -inf or NaN)"
            )
        if not self.allow_unreachable and bool(unreachable.any()):
            raise ValueError(
                f"every one of the K = {self.n_rollouts} rollouts has infinite cost for {_where(unreachable)} (log Ẑ = -inf: "
                "no sample says which control is better); fix the costs or the state, or pass allow_unreachable=True"
            )


def _where(mask: Tensor) -> str:
    """The first ``(task, batch index)`` of a ``(F, *B)`` mask, and how many more there are."""
    task, *state = (int(i) for i in mask.nonzero()[0])
    more = int(mask.sum()) - 1
    return f"task {task} at batch index {tuple(state)}" + (f" (and {more} more)" if more else "")
