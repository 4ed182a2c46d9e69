"""A desirability model from any differentiable ``log_z(x, t)``: the slot for a learned ``log_z_θ``.

The control follows the LSOC identity ``u^f = σσᵀ B(x)ᵀ ∇_x log Z^f(x, t)`` (docs/math.md §1), by
autograd, for all ``F`` tasks in one batched backward pass.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager

import torch
from torch import Tensor

from .._validate import check_compatible, check_dtype, check_state_size
from ._dynamics import ControlAffineSDE
from ._estimate import DesirabilityEstimate
from ._noise import ControlNoise


@contextmanager
def autograd_on():
    """Autograd on, also inside inference mode (a learned model's control step), where it is off."""
    with torch.inference_mode(False), torch.enable_grad():
        yield


def ordinary(x: Tensor) -> Tensor:
    """``x``, or an ordinary copy of an inference-mode tensor (which autograd cannot record)."""
    return x.clone() if x.is_inference() else x


def task_gradients(fn: Callable[[Tensor], Tensor], x: Tensor, n_tasks: int) -> tuple[Tensor, Tensor]:
    """``fn(x) (F, *B)`` and its per-task gradient ``∂fn^f/∂x (F, *B, nx)``, detached.

    One backward pass for all ``F`` tasks: with ``F > 1``, ``fn`` is evaluated on ``F`` copies of
    ``x`` and copy ``f`` keeps task ``f`` (points of a batch are independent, so a task's gradient
    is that of its sum over the batch): cheaper than a batched (vmapped) backward for the few
    tasks of a subsystem.
    """
    with autograd_on():
        x = ordinary(x)
        if n_tasks == 1:
            xg = x.detach().requires_grad_(True)
            values = fn(xg)
            _check_tasks(values, 1, x)
            return values.detach(), _gradient(values, xg).unsqueeze(0)
        copies = x.detach().unsqueeze(0).expand(n_tasks, *x.shape).clone().requires_grad_(True)
        every = fn(copies)  # (F, F, *B): task f' at copy f
        _check_tasks(every, n_tasks, copies)
        own = torch.diagonal(every, dim1=0, dim2=1).movedim(-1, 0)  # (F, *B)
        grad = _gradient(own, copies)
    return own.detach(), grad


def _gradient(values: Tensor, x: Tensor) -> Tensor:
    """``∂(Σ values)/∂x``; zeros where ``values`` do not depend on ``x`` (a constant ``log_z``, whose
    graph autograd has no gradient to follow)."""
    if not values.requires_grad:
        return torch.zeros_like(x)
    (grad,) = torch.autograd.grad(values.sum(), x, allow_unused=True, materialize_grads=True)
    return grad


def _check_tasks(values: Tensor, n_tasks: int, x: Tensor) -> None:
    if values.shape != (n_tasks, *x.shape[:-1]):
        raise ValueError(f"log_z must return (F, *B) = {(n_tasks, *x.shape[:-1])}, got {tuple(values.shape)}")


def lsoc_control(grad_log_z: Tensor, x: Tensor, dynamics: ControlAffineSDE, noise: ControlNoise) -> Tensor:
    """``u = σσᵀ B(x)ᵀ ∇ log Z``: ``(F, *B, nx)`` at ``x (*B, nx)`` -> ``(F, *B, nu)``."""
    return dynamics.control_adjoint(x, grad_log_z) @ noise.covariance.T


class GradientDesirability:
    """Wraps ``log_z(x (*B, nx), t) -> (F, *B)`` as a :class:`~._estimate.DesirabilityModel`.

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
        """``x (*B, nx)`` -> ``log_z (F, *B)``, ``control (F, *B, nu)`` (no ESS: nothing is sampled); ``x`` of
        another size, dtype or device than the dynamics and noise is refused, naming both."""
        check_dtype("x", x)
        check_state_size(x, self.nx)
        check_compatible(noise=self.noise, x=x)
        log_z, grad = task_gradients(lambda xg: self.log_z_fn(xg, t), x, self.n_tasks)
        return DesirabilityEstimate(log_z=log_z, control=lsoc_control(grad, x, self.dynamics, self.noise))
