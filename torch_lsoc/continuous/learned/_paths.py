"""Training paths: the forward SDE under the learned control (detached) plus exploration.

The identity a learned value is trained on holds along paths of ``dx = f dt + B(u dt + σ dw)``
for *any* adapted control ``u`` (docs/math.md §1), so the paths may follow the current network's
control, perturbed to explore, and may be reused for several optimisation steps. Every path runs
on one time grid ``t_n = n·dt`` to ``t_f``; a path that starts later waits at its start state
until its start step (masked out of every loss). With ``substeps = k`` each step of the grid is
simulated as ``k`` Euler–Maruyama steps of ``dt/k`` under the step's control (the network is
evaluated on the grid only): an Euler chain of step ``dt`` is not a sample of the SDE, and its
mean drifts from the SDE's by O(dt²) a step, which the losses would learn as an O(dt) error of
``V`` (docs/math.md §1). Shapes: ``N`` steps, ``B`` paths, ``F`` tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._dynamics import ControlAffineSDE
from .._gradient import lsoc_control
from .._noise import ControlNoise
from .._rollout import euler_maruyama_step


@dataclass(frozen=True)
class TrainingPaths:
    """A batch of training paths.

    Attributes:
        states: ``(N+1, B, nx)``; controls: ``(N, B, nu)`` applied controls ``u`` (without the
            noise); noise: ``(N, B, nu)`` standard-normal increments of each grid step
            (``Δw = √dt · noise``, the sum over its substeps).
        times: ``(N+1,)``; start: ``(B,)`` each path's start step; params: ``(B, p)`` task
            parameters (conditioned networks) or ``None``; follows: ``(B,)`` the task whose
            control each path follows.
    """

    states: Tensor
    controls: Tensor
    noise: Tensor
    times: Tensor
    start: Tensor
    params: Tensor | None
    follows: Tensor

    @property
    def active(self) -> Tensor:
        """``(N, B)``: step ``n`` of path ``b`` is part of the path (``n >= start_b``)."""
        steps = torch.arange(self.controls.shape[0], device=self.start.device)
        return steps.unsqueeze(1) >= self.start.unsqueeze(0)


def own_paths(follows: Tensor, n_tasks: int) -> Tensor:
    """``(F, B)``: path ``b`` follows task ``f``'s control."""
    return follows == torch.arange(n_tasks, device=follows.device).unsqueeze(1)


def exploration_noise(shape: tuple[int, ...], std: Tensor, rho: float, generator: torch.Generator, like: Tensor) -> Tensor:
    """``(N, B, nu)`` stationary AR(1) perturbations with per-channel s.d. ``std`` and correlation ``ρ`` per step."""
    xi = torch.randn(shape, generator=generator, dtype=like.dtype, device=like.device) * std
    if rho == 0.0:
        return xi
    out = torch.empty_like(xi)
    out[0] = xi[0]
    scale = math.sqrt(1 - rho * rho)
    for n in range(1, shape[0]):
        out[n] = rho * out[n - 1] + scale * xi[n]
    return out


def sample_training_paths(network, dynamics: ControlAffineSDE, noise: ControlNoise, x0: Tensor, start: Tensor, *,
                          dt: float, n_steps: int, params: Tensor | None, follows: Tensor, exploration: Tensor,
                          correlation: float, generator: torch.Generator, controlled: bool = True,
                          control_limit: Tensor | None = None, substeps: int = 1) -> TrainingPaths:
    """Simulate ``B`` paths from ``x0 (B, nx)`` at start steps ``start (B,)``.

    Path ``b`` applies task ``follows_b``'s learned control ``σσᵀBᵀ∇log Z_θ`` (``controlled``;
    else none) plus exploration of s.d. ``exploration (nu,)`` and per-step correlation ``correlation``.
    ``control_limit (nu,)`` bounds the learned part per channel: early in training a network's
    control can be far too large and throw the paths out of the region of interest, and the
    identity the losses use holds for the bounded control as for any other. ``substeps``: Euler
    steps per grid step (the module's docstring says why).
    """
    B, nu = x0.shape[0], noise.nu
    times = torch.arange(n_steps + 1, dtype=x0.dtype, device=x0.device) * dt
    fine = torch.randn((n_steps, substeps, B, nu) if substeps > 1 else (n_steps, B, nu), generator=generator, dtype=x0.dtype,
                       device=x0.device)
    push = exploration_noise((n_steps, B, nu), exploration, correlation, generator, x0)
    h = dt / substeps
    noise_velocity = fine @ (noise.sigma.T / math.sqrt(h))
    z = fine.sum(1) / math.sqrt(substeps) if substeps > 1 else fine
    states = x0.new_empty(n_steps + 1, B, x0.shape[-1])
    controls = torch.empty_like(push)
    x = states[0] = x0
    for n in range(n_steps):
        if controlled:
            with torch.no_grad():
                _, grad_v = network.value_and_grad_unchecked(x, times[n], params, heads=follows)
            u = lsoc_control(-grad_v[0] / network.lam, x, dynamics, noise)
            if control_limit is not None:
                u = torch.maximum(torch.minimum(u, control_limit), -control_limit)
            controls[n] = u + push[n]
        else:
            controls[n] = push[n]
        if substeps == 1:
            moved = euler_maruyama_step(dynamics, x, float(times[n]), controls[n] + noise_velocity[n], dt)
        else:
            moved = x
            for j in range(substeps):
                moved = euler_maruyama_step(dynamics, moved, float(times[n]) + j * h, controls[n] + noise_velocity[n, j], h)
        x = states[n + 1] = torch.where((n >= start).unsqueeze(-1), moved, x)
    return TrainingPaths(states, controls, z, times, start, params, follows)
