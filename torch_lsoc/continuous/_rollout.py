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

from ._dynamics import ControlAffineSDE
from ._noise import ControlNoise

Proposal = Tensor | Callable[[Tensor, float], Tensor] | None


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
    """

    final_states: Tensor
    running_cost: Tensor
    girsanov_cost: Tensor
    controls: Tensor
    states: Tensor | None
    t0: float
    dt: float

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
    for the checked entry point).

    Args:
        x0: ``(*B, nx)`` start states.
        proposal: ``None`` (passive), an open-loop sequence ``(T, nu)`` or ``(T, *B, nu)``, or a
            feedback ``û(x, t): (*B, K, nx) -> (*B, K, nu)``.
        running_cost: ``q(x, t): (*B, K, nx) -> (*B, K)``, or ``None`` for none. A cost with a
            true ``time_invariant`` attribute is evaluated once on all ``T`` steps' states after
            the loop (one call instead of ``T``: on small batches the per-call overhead dominates).
    """
    batch = x0.shape[:-1]
    T, K, nu = horizon, n_rollouts, noise.nu
    # z ~ N(0, I): Δw = √dt z, and the noise velocity σΔw/dt = σ z/√dt, built in one pass.
    z = torch.randn((T, *batch, K, nu), generator=generator, dtype=x0.dtype, device=x0.device)
    noise_velocity = z * (noise.sigma_diagonal / math.sqrt(dt)) if noise.diagonal else z @ (noise.sigma.T / math.sqrt(dt))
    x = x0.unsqueeze(-2).expand(*batch, K, x0.shape[-1])
    cost = x.new_zeros(*batch, K)
    girsanov = x.new_zeros(*batch, K)
    states = x.new_empty(T + 1, *batch, K, x.shape[-1]) if store_states else None
    cost_at_end = running_cost is not None and bool(getattr(running_cost, "time_invariant", False))
    path = (states if states is not None else x.new_empty(T, *batch, K, x.shape[-1])) if cost_at_end else None
    feedback = callable(proposal)
    if feedback:
        controls = x.new_empty(T, *batch, K, nu)
    else:
        controls = noise_velocity
        if proposal is not None:
            u_hat = (proposal if proposal.ndim > 2 else proposal.reshape(T, *(1,) * len(batch), nu)).unsqueeze(-2)
            controls = controls + u_hat
            girsanov = girsanov + (0.5 * dt * ((u_hat @ noise.control_weight) * u_hat).sum((0, -1))
                                   + math.sqrt(dt) * ((u_hat @ noise.weight_sigma) * z).sum((0, -1)))
    for i in range(T):
        t = t0 + i * dt
        if states is not None:
            states[i] = x
        elif path is not None:
            path[i] = x
        if running_cost is not None and not cost_at_end:
            cost.add_(running_cost(x, t))
        if feedback:
            u_hat = proposal(x, t)
            girsanov = (girsanov + 0.5 * dt * ((u_hat @ noise.control_weight) * u_hat).sum(-1)
                        + math.sqrt(dt) * ((u_hat @ noise.weight_sigma) * z[i]).sum(-1))
            controls[i] = u_hat + noise_velocity[i]
        x = euler_maruyama_step(dynamics, x, t, controls[i], dt)
    if states is not None:
        states[T] = x
    if cost_at_end:
        cost = running_cost(path[:T], t0).sum(0)
    return Rollouts(x, cost * dt, girsanov, controls, states, float(t0), float(dt))
