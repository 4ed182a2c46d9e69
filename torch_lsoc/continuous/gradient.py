"""A desirability model from any differentiable ``log_z(x, t)``: the slot for a learned ``log_z_θ``.

The control follows the LSOC identity ``u^f = σσᵀ B(x)ᵀ ∇_x log Z^f(x, t)`` (DESIGN §1), by
autograd, for all ``F`` tasks in one batched backward pass.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ._validate import check_compatible
from .dynamics import ControlAffineSDE
from .estimate import DesirabilityEstimate
from .noise import ControlNoise


class GradientDesirability:
    """Wraps ``log_z(x (*B, nx), t) -> (F, *B)`` as a :class:`~.estimate.DesirabilityModel`.

    Args:
        log_z: a differentiable function (a closed form, or a trained network ``log_z_θ``).
        dynamics: gives ``B(x)``; noise: gives ``σσᵀ``; n_tasks: ``F``.
    """

    def __init__(self, log_z: Callable[[Tensor, float], Tensor], dynamics: ControlAffineSDE, noise: ControlNoise, n_tasks: int):
        if noise.nu != dynamics.nu:
            raise ValueError(f"noise has nu = {noise.nu} control channels but dynamics has nu = {dynamics.nu}")
        check_compatible(noise=noise, dynamics=dynamics)
        self.log_z_fn, self.dynamics, self.noise = log_z, dynamics, noise
        self.n_tasks, self.nx, self.nu = int(n_tasks), dynamics.nx, dynamics.nu

    def estimate(self, x: Tensor, t: float) -> DesirabilityEstimate:
        """``x (*B, nx)`` -> ``log_z (F, *B)``, ``control (F, *B, nu)`` (no ESS: nothing is sampled)."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            log_z = self.log_z_fn(xg, t)
            if log_z.shape != (self.n_tasks, *x.shape[:-1]):
                raise ValueError(f"log_z must return (F, *B) = {(self.n_tasks, *x.shape[:-1])}, got {tuple(log_z.shape)}")
            eye = torch.eye(self.n_tasks, dtype=log_z.dtype, device=log_z.device)
            seeds = eye.reshape(self.n_tasks, self.n_tasks, *(1,) * (log_z.ndim - 1)).expand(self.n_tasks, *log_z.shape)
            (grad,) = torch.autograd.grad(log_z, xg, grad_outputs=seeds, is_grads_batched=True)
        # grad (F, *B, nx) -> Bᵀ ∇ (F, *B, nu) -> σσᵀ Bᵀ ∇.
        b = self.dynamics.control_matrix(x)
        control = (b.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1) @ self.noise.covariance.T
        return DesirabilityEstimate(log_z=log_z.detach(), control=control)
