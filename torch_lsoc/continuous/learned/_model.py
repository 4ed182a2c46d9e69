"""A learned value as a :class:`~.._estimate.DesirabilityModel`, and its Theorem 2 composite as a function.

``log Z^f = −V^f/λ`` and ``u^f = σσᵀBᵀ∇log Z^f = −σσᵀBᵀ∇V^f/λ``, from the value's own input
gradient (no autograd, no rollouts). Every controller, composite and closed-loop runner that takes
a desirability model takes it; :class:`~.._gradient.GradientDesirability` of ``value.log_z`` gives
the same controls by autograd. Shapes: ``F`` tasks, ``B`` any batch.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ..._compose import check_log_weights, compose_log_z
from ..._validate import check_compatible
from .._dynamics import ControlAffineSDE
from .._estimate import DesirabilityEstimate
from .._gradient import lsoc_control
from .._noise import ControlNoise


class LearnedDesirability:
    """``F`` tasks' ``log Z`` and optimal controls from a learned value.

    Args:
        value: a :class:`~._value.ValueNetwork` or :meth:`~.value.ConditionedValueNetwork.tasks`.
        dynamics: gives ``B(x)``; noise: gives ``σσᵀ`` (its ``λ`` must be the value's).
    """

    def __init__(self, value, dynamics: ControlAffineSDE, noise: ControlNoise):
        if abs(noise.lam - value.lam) > 1e-12 * value.lam:
            raise ValueError(f"noise.lam = {noise.lam} differs from the learned value's lam = {value.lam}")
        if value.nx != dynamics.nx or noise.nu != dynamics.nu:
            raise ValueError(f"dimensions differ: value nx = {value.nx}, dynamics (nx, nu) = ({dynamics.nx}, {dynamics.nu}), noise nu = {noise.nu}")
        check_compatible(value=value, noise=noise, dynamics=dynamics)
        self.value, self.dynamics, self.noise = value, dynamics, noise
        self.n_tasks, self.nx, self.nu = value.n_tasks, dynamics.nx, dynamics.nu

    def estimate(self, x: Tensor, t: float) -> DesirabilityEstimate:
        """``x (*B, nx)`` -> ``log_z (F, *B)``, ``control (F, *B, nu)``."""
        # Inference mode rather than no_grad: no version counters either, about a tenth of a small
        # batch's step. Its outputs are used at once, outside it, by functional ops only.
        with torch.inference_mode():
            v, grad_v = self.value.value_and_grad(x, t)
        minus_lam = -self.value.lam  # one division each, the same values as −v/λ
        return DesirabilityEstimate(log_z=v / minus_lam, control=lsoc_control(grad_v / minus_lam, x, self.dynamics, self.noise))


def composite_log_z(value, log_weights: Tensor) -> Callable[[Tensor, float], Tensor]:
    """Theorem 2 on learned heads as a function: ``log Z_new(x, t) = logsumexp_f(log w̃_f + log Z_θ^f)``, ``(1, *B)``.

    Wrapped in :class:`~.._gradient.GradientDesirability` its autograd control equals ``Σ_f W_f u^f``.
    ``log_weights (F,)``: each finite or ``-inf`` (a task left out), not all ``-inf``.
    """
    log_weights = check_log_weights(log_weights, value.n_tasks, value.dtype, value.device)
    return lambda x, t: compose_log_z(value.log_z(x, t), log_weights, checked=True).unsqueeze(0)
