"""Expectations under desirability policies ``u(x̄'|x̄) ∝ p̄(x̄'|x̄) exp(φ(x̄'))``, in log space.

Every policy this library produces has that form (optimal, composite, basis): ``φ`` is a
(possibly composite) ``log_z``. ``E_u[g](x̄) = exp(log G[e^φ g](x̄) - log G[e^φ](x̄))`` for ``g ≥ 0``,
computed as one positive mode product in log space after a shift (see :func:`policy_expectation`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._operator import JOINT_EXP_FLOOR, JOINT_SAFE_LOG_SUM, Buffers, _joint_linear, finite, log_passive_apply
from ._passive import KroneckerPassive


def log_gain(log_z: Tensor, passive: KroneckerPassive) -> Tensor:
    """``log G[Z](x̄) = log Σ_x̄' p̄(x̄'|x̄) Z(x̄')``: ``(*B, S_1..S_k) -> (*B, S_1..S_k)``."""
    return log_passive_apply(log_z, passive)


def policy_expectation(potential: Tensor, passive: KroneckerPassive, buffers: Buffers | None = None):
    """``g ↦ E_u[g]`` for ``u ∝ p̄ exp(potential)``; ``potential, g: (F, S_1..S_k)``.

    A ``g`` with negative entries is shifted by ``c = max(-g)`` per task so one positive mode
    product serves (``E[g] = E[g + c] - c``, since ``u`` sums to one; absolute error
    ``~ eps · c``); a non-negative ``g`` (a cost-to-go) is not shifted and keeps full relative
    precision.
    ``g`` is not read where ``potential = -inf`` (``u = 0`` there). ``buffers``: a pool that
    every product of the returned function shares (see :func:`.log_passive_apply`).
    """
    buffers = Buffers() if buffers is None else buffers
    normaliser = log_passive_apply(potential, passive, buffers)
    reachable = torch.isfinite(potential)
    lead = (-1,) + (1,) * (potential.ndim - 1)

    def expect(g: Tensor) -> Tensor:
        g = torch.where(reachable, g, 0)
        shift = (-g).clamp_min(0).flatten(1).amax(1).reshape(lead)
        mapped = (log_passive_apply(potential + (g + shift).log(), passive, buffers) - normaliser).exp()
        return mapped - shift

    return expect, normaliser


def linear_expectation(potential: Tensor, normaliser: Tensor, passive: KroneckerPassive, buffers: Buffers | None = None):
    """``v ↦ E_u[v]`` for ``v`` of any sign in linear space, or ``None`` where the spread of
    ``potential`` does not allow it; ``normaliser`` is :func:`policy_expectation`'s. The operator
    GMRES applies.

    ``E_u[v](x̄) = G[e^{φ - s} v](x̄) · e^{s - N(x̄)}`` with ``s`` each task's max of ``φ`` and
    ``N = log G[e^φ]``: one multiply, the joint linear product and one multiply per call, against a
    log, a log-space product and an exp. Its absolute error is ``~ eps · E_u[|v|]``, as the shifted
    log-space form's ``eps · max(-v)``, wherever ``N - s`` stays above the joint path's trusted sum
    (float64 ``-550``, float32 ``-58``: no state's normaliser is made of floored terms).
    """
    buffers = Buffers() if buffers is None else buffers
    lead = potential.ndim - len(passive.factors)
    shift = torch.nan_to_num(potential.amax(tuple(range(lead, potential.ndim)), keepdim=True), neginf=0.0)
    reached = finite(normaliser)
    if not bool(torch.where(reached, normaliser - shift, math.inf).amin() >= JOINT_SAFE_LOG_SUM[potential.dtype]):
        return None
    weights = torch.where(finite(potential), (potential - shift).clamp_min(JOINT_EXP_FLOOR[potential.dtype]).exp(), 0)
    inverse = torch.where(reached, (shift - normaliser).exp(), 0)

    def expect(v: Tensor) -> Tensor:
        return _joint_linear(torch.mul(v, weights, out=buffers.take(v)), passive, lead, buffers).mul_(inverse)

    return expect


def signed_policy_expectation(potential: Tensor, passive: KroneckerPassive, buffers: Buffers | None = None):
    """:func:`policy_expectation` for ``v`` of any sign: :func:`linear_expectation` where the spread allows."""
    expect, normaliser = policy_expectation(potential, passive, buffers)
    return linear_expectation(potential, normaliser, passive, buffers) or expect, normaliser


def evaluation_operator(expect, shape: tuple[int, ...], active: Tensor):
    """``v ↦ (I - Π) v`` on flat ``(F, n)`` vectors supported on ``active (F, n)``, with ``Π``
    the policy behind ``expect`` (from :func:`policy_expectation`) over states ``shape = (F, *S)``."""

    def apply(v: Tensor) -> Tensor:
        v = torch.where(active, v, 0)
        return torch.where(active, v - expect(v.reshape(shape)).reshape(shape[0], -1), 0)

    return apply

