"""Batched Euler–Maruyama rollouts of a control-affine SDE under a proposal control.

Shapes: ``B`` any batch of start states, ``K`` rollouts per start state, ``T`` steps.
The only Python loop is over time; all noise is drawn up front from one ``torch.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import untracked
from ._dynamics import ControlAffineSDE
from ._noise import ControlNoise

Proposal = Tensor | Callable[[Tensor, float], Tensor] | None

# Below this many draws the inverse CDF's four operations cost more than torch.randn's scalar loop
# (break-even measured between 512 and 1024 draws on 2 threads: 8.4 against 7.9 µs at 512).
INVERSE_CDF_MIN = 1024


@dataclass(frozen=True)
class Rollouts:
    """``K`` controlled rollouts from each of ``*B`` start states, with what the estimator needs.

    Attributes:
        final_states: ``(*B, K, nx)`` states at ``t0 + T·dt``.
        running_cost: ``(*B, K)`` ``∫ q dt`` by the left-point rule.
        girsanov_cost: ``(*B, K)`` ``∫ ½ ûᵀRû dt + ∫ ûᵀRσ dw`` (zero without a proposal).
        controls: ``(T, *B, K, nu)`` applied controls ``v = û + σ Δw / dt`` (noise included).
        states: ``(T+1, *B, K, nx)`` full paths, or ``None`` unless asked for.
        t0, dt: start time and step.
        lam: the temperature of the noise they were drawn with (its ``R = λ(σσᵀ)⁻¹`` is in the
            Girsanov term), or ``None`` where not known.
    """

    final_states: Tensor
    running_cost: Tensor
    girsanov_cost: Tensor
    controls: Tensor
    states: Tensor | None
    t0: float
    dt: float
    lam: float | None = None

    @property
    def n_rollouts(self) -> int:
        return self.final_states.shape[-2]


def euler_maruyama_step(dynamics: ControlAffineSDE, x: Tensor, t: float, control: Tensor, dt: float) -> Tensor:
    """One step ``x + f(x,t) dt + B(x) v dt`` with ``v = u + σ Δw / dt`` already holding the noise.

    ``(*B, nx), (*B, nu) -> (*B, nx)``.
    """
    return torch.add(x, dynamics.velocity(x, t, control), alpha=dt)


def sample_rollouts(
    dynamics: ControlAffineSDE,
    noise: ControlNoise,
    x0: Tensor,
    *,
    dt: float,
    horizon: int,
    n_rollouts: int,
    t0: float = 0.0,
    proposal: Proposal = None,
    running_cost: Callable[[Tensor, float], Tensor] | None = None,
    generator: torch.Generator | None = None,
    store_states: bool = False,
) -> Rollouts:
    """Simulate ``dx = f dt + B(û dt + σ dw)`` ``K`` times from each start state.

    Inputs are trusted (see :class:`~torch_lsoc.continuous._path_integral.PathIntegralEstimator`
    for the checked entry point), except an open-loop proposal's number of steps and a feedback
    proposal's first output (its dtype, device and shape).

    Args:
        x0: ``(*B, nx)`` start states.
        proposal: ``None`` (passive), an open-loop sequence ``(T, nu)`` or ``(T, *B, nu)``, or a
            feedback ``û(x, t): (*B, K, nx) -> (*B, K, nu)``.
        running_cost: ``q(x, t): (*B, K, nx) -> (*B, K)``, or ``None`` for none. A cost with a
            true ``time_invariant`` attribute is evaluated once on all ``T`` steps' states
            (one call instead of ``T``: on small batches the per-call overhead dominates).

    An open-loop proposal's horizon is integrated in one call (:meth:`ControlAffineSDE.integrate`),
    a feedback one step by step; either way every step's states ``(T+1, *B, K, nx)`` are held
    while the rollouts run (the memory of ``store_states``, which only decides whether they are returned).
    """
    z = rollout_draws(x0, horizon, n_rollouts, noise.nu, generator)
    return rollouts_from_noise(dynamics, noise, x0, z, dt=float(dt), t0=float(t0), proposal=proposal,
                               running_cost=running_cost, store_states=store_states)


def rollouts_from_noise(dynamics: ControlAffineSDE, noise: ControlNoise, x0: Tensor, z: Tensor, *, dt: float,
                        t0: float = 0.0, proposal: Proposal = None, running_cost: Callable[[Tensor, float], Tensor] | None = None,
                        store_states: bool = False) -> Rollouts:
    """:func:`sample_rollouts` from given draws ``z (T, *B, K, nu)`` of ``N(0, 1)``: everything after
    the generator, so that it can run under ``torch.compile`` (a generator cannot). ``t0`` and
    ``dt`` are kept as given (floats): ``float()`` of a traced time would compile anew for every time."""
    batch = x0.shape[:-1]
    T, K, nu = z.shape[0], z.shape[-2], noise.nu
    x = x0.unsqueeze(-2).expand(*batch, K, x0.shape[-1])
    if callable(proposal):
        states, controls, girsanov = _feedback_rollouts(dynamics, noise, x, z, _noise_velocity(noise, z, dt), proposal, t0, dt)
    else:
        if proposal is None:
            controls, girsanov = _noise_velocity(noise, z, dt, in_place=True), x.new_zeros(*batch, K)
        else:
            if proposal.shape[0] != T:  # one step would broadcast over all T, its ½ûᵀRû dt counted once
                raise ValueError(f"an open-loop proposal must have horizon = {T} steps, got shape {tuple(proposal.shape)}")
            u_hat = (proposal if proposal.ndim > 2 else proposal.reshape(T, *(1,) * len(batch), nu)).unsqueeze(-2)
            drive = u_hat @ noise.weight_sigma
            girsanov = 0.5 * dt * ((u_hat @ noise.control_weight) * u_hat).sum((0, -1)) + math.sqrt(dt) * _noise_term(drive, z)
            # z is done with once the noise term has it, so the controls may take its memory, unless
            # autograd saved z for the drive's gradient (the noise term's matmul does).
            controls = _noise_velocity(noise, z, dt, plus=u_hat, in_place=untracked(drive))
        # Open loop: the whole horizon at once (a model with a closed form takes a few passes, not T steps).
        states = dynamics.integrate(x, controls, t0, dt)
    if running_cost is None:
        cost = x.new_zeros(*batch, K)
    elif bool(getattr(running_cost, "time_invariant", False)):
        cost = running_cost(states[:T], t0).sum(0)
    else:
        cost = x.new_zeros(*batch, K)
        for i in range(T):
            cost.add_(running_cost(states[i], t0 + i * dt))
    x = states[T]
    states = states if store_states else None
    return Rollouts(x, cost * dt, girsanov, controls, states, t0, dt, noise.lam)


def rollout_draws(x0: Tensor, horizon: int, n_rollouts: int, nu: int, generator: torch.Generator | None) -> Tensor:
    """The draws ``z (T, *B, K, nu)`` of ``N(0, I)`` for ``K`` rollouts from each of ``x0 (*B, nx)``:
    ``Δw = √dt z``, and the noise velocity ``σΔw/dt = σ z/√dt``."""
    return standard_normal((horizon, *x0.shape[:-1], n_rollouts, nu), generator, x0.dtype, x0.device)


def standard_normal(shape: tuple[int, ...], generator: torch.Generator | None, dtype: torch.dtype,
                    device: torch.device) -> Tensor:
    """Independent ``N(0, 1)`` draws of ``shape`` from ``generator``.

    On CPU in float64, ``torch.randn`` turns its uniforms into normals by the Box–Muller transform
    in scalar code, on one thread; here each of torch's uniforms ``u = k 2⁻⁵³`` gives one normal by
    the inverse CDF, ``√2 erfinv(2u − 1 + 2⁻⁵³)``: the quantile of the midpoint ``(k + ½) 2⁻⁵³`` of
    the uniform's cell, so the draws are symmetric about 0, finite (at most 8.29 in magnitude) and
    within 1.8 ulp of the exact quantile (checked against a 40-digit ``erfinv`` at 20 404 cells,
    20 000 random ones and 404 spaced towards ±1: at most 1.73 ulp). One vectorised pass that runs on every thread, where the
    Box–Muller transform as tensor operations took six passes of half the size, each below torch's
    grain for a second thread: 20 × 512 × 6 draws took 312 µs against 639 µs for that transform and
    795 µs for ``torch.randn`` (2 threads, interleaved in one process), 10.8 against 14.4 µs for
    ``torch.randn`` at 1024 draws. Elsewhere (fewer draws; float32, whose ``randn`` is vectorised on
    CPU; CUDA) it is ``torch.randn``.
    """
    if device.type != "cpu" or dtype != torch.float64 or math.prod(shape) < INVERSE_CDF_MIN:
        return torch.randn(shape, generator=generator, dtype=dtype, device=device)
    return normal_quantile_(centred_uniforms(shape, generator))


def centred_uniforms(shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
    """``2u − 1 + 2⁻⁵³`` for torch's float64 uniforms ``u = k 2⁻⁵³``, i.e. ``(2k + 1 − 2⁵³) 2⁻⁵³``:
    the midpoints of the uniforms' cells mapped to ``(−1, 1)``, symmetric about 0, never ±1.

    In the generator's own pass: ``uniform_(a, b)`` returns ``u (b − a) + a``, and with
    ``a = −1 + 2⁻⁵³``, ``b = 1`` the width ``b − a`` rounds to 2, so every value is exact (an odd
    integer below 2⁵³ times 2⁻⁵³); two more passes over the draws (``2u``, ``− (1 − 2⁻⁵³)``) cost
    50–60 µs of a 1.5 ms control update (20 × 512 × 6 draws, 2 threads).
    """
    return torch.empty(shape, dtype=torch.float64, device="cpu").uniform_(-1.0 + 2.0**-53, 1.0, generator=generator)


def normal_quantile_(y: Tensor) -> Tensor:
    """``√2 erfinv(y)`` in place: the standard normal quantile of ``(1 + y) / 2``."""
    return y.erfinv_().mul_(math.sqrt(2.0))


def _noise_velocity(noise: ControlNoise, z: Tensor, dt: float, plus: Tensor | None = None, in_place: bool = False) -> Tensor:
    """``σ z / √dt`` (``+ plus``, broadcast), in one pass where ``σ`` is diagonal; ``in_place``: the
    caller is done with ``z``, so the result may take its memory there (the same numbers: one fewer
    buffer of the draws' size to allocate and fill), where no autograd tracks an operand."""
    if not noise.diagonal:
        out = z @ (noise.sigma.T / math.sqrt(dt))
        return out if plus is None else out.add_(plus)
    scale = noise.sigma_diagonal / math.sqrt(dt)
    out = z if in_place and untracked(z, scale, plus) else None
    return torch.mul(z, scale, out=out) if plus is None else torch.addcmul(plus, z, scale, out=out)


def _noise_term(drive: Tensor, z: Tensor) -> Tensor:
    """``Σ_t drive_tᵀ z_t``: ``drive (T, *B, 1, nu)`` (or broadcast), ``z (T, *B, K, nu)`` -> ``(*B, K)``.

    One batched matrix-vector product per step, then a sum over the (leading, contiguous) time
    axis: no copy of ``z``, and no reduction over the short trailing ``nu`` axis (the slow kind on CPU).
    """
    return (z @ drive.transpose(-1, -2)).squeeze(-1).sum(0)


def _check_feedback(u_hat, x: Tensor, nu: int) -> None:
    """A feedback proposal's first output: a tensor of ``x``'s dtype and device, ``(*B, K, nu)`` or a
    shape whose leading axes broadcast to it."""
    expected = (*x.shape[:-1], nu)
    if not isinstance(u_hat, Tensor):
        raise TypeError(f"a feedback proposal û(x, t) must return a tensor {expected}, got {type(u_hat).__name__}")
    if u_hat.dtype != x.dtype or u_hat.device != x.device:
        raise TypeError(f"a feedback proposal returned {u_hat.dtype} on {u_hat.device} for states {x.dtype} on {x.device}")
    leading = zip(u_hat.shape[-2::-1], expected[-2::-1], strict=False)  # u_hat's axes before nu, from the last
    if not 1 <= u_hat.ndim <= len(expected) or u_hat.shape[-1] != nu or any(n not in (1, e) for n, e in leading):
        raise ValueError(f"a feedback proposal û(x, t) must map (*B, K, nx) to (*B, K, nu) = {expected}, got {tuple(u_hat.shape)}")


def _feedback_rollouts(dynamics, noise, x, z, noise_velocity, proposal, t0: float, dt: float):
    """Step by step under a feedback proposal ``û(x, t)``: ``(states, controls, girsanov)``."""
    T = z.shape[0]
    states = x.new_empty(T + 1, *x.shape)
    controls = torch.empty_like(noise_velocity)
    girsanov = x.new_zeros(x.shape[:-1])
    for i in range(T):
        t = t0 + i * dt
        states[i] = x
        u_hat = proposal(x, t)
        if i == 0:
            _check_feedback(u_hat, x, noise.nu)
        girsanov = (girsanov + 0.5 * dt * ((u_hat @ noise.control_weight) * u_hat).sum(-1)
                    + math.sqrt(dt) * ((u_hat @ noise.weight_sigma) * z[i]).sum(-1))
        controls[i] = u_hat + noise_velocity[i]
        x = euler_maruyama_step(dynamics, x, t, controls[i], dt)
    states[T] = x
    return states, controls, girsanov
