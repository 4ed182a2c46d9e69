"""The relative-entropy loss: the expected cost of the learned control's own closed loop.

Under ``dx = f dt + B(u_θ dt + σ dw)`` with the learned control ``u_θ = −R⁻¹Bᵀ∇V_θ``
(``R = λ(σσᵀ)⁻¹``), the expected cost ``E[∫ (q + ½ u_θᵀ R u_θ) dt + h(x_T)]`` from a start equals
``V(x_0, t_0) + λ KL(P^{u_θ} ‖ P^{u*})`` (Nüsken & Richter 2021): it is smallest exactly at the
optimal control. Its gradient flows through the simulated path (each step's control moves every
later state), so it corrects the control where the closed loop goes wrong, while the residual
losses see the control only through the slope of ``V_θ`` at states the paths visit. It does not
fix the level of ``V_θ`` (only ``∇V_θ`` enters), so the trainer adds the path loss on the same
paths, detached. Shapes: ``N`` steps, ``B`` paths, ``F`` tasks.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._dynamics import ControlAffineSDE
from .._gradient import lsoc_control
from .._noise import ControlNoise
from .._rollout import euler_maruyama_step
from ._paths import TrainingPaths, own_paths


def closed_loop_costs(network, dynamics: ControlAffineSDE, noise: ControlNoise, running_cost, x0: Tensor, start: Tensor, *,
                      dt: float, n_steps: int, params: Tensor | None, follows: Tensor, generator: torch.Generator,
                      z: Tensor | None = None) -> tuple[Tensor, TrainingPaths]:
    """Simulate ``B`` paths from ``x0 (B, nx)`` at start steps ``start (B,)``, path ``b`` under task
    ``follows_b``'s learned control and the model noise (``z (N, B, nu)`` standard normal; ``None``:
    drawn from ``generator``), keeping the graph to the network's parameters.

    Returns each path's cost ``(B,)`` (running and control cost from its start step, final cost at
    ``t_f``; differentiable) and the paths, detached, for the residual losses.
    """
    B, nu = x0.shape[0], noise.nu
    times = torch.arange(n_steps + 1, dtype=x0.dtype, device=x0.device) * dt
    if z is None:
        z = torch.randn((n_steps, B, nu), generator=generator, dtype=x0.dtype, device=x0.device)
    noise_velocity = z @ (noise.sigma.T / math.sqrt(dt))
    rows = torch.arange(B, device=x0.device)
    x, states, controls = x0, [x0], []
    cost = x0.new_zeros(B)
    for n in range(n_steps):
        t = float(times[n])
        _, grad_v = network.value_and_grad_unchecked(x, times[n], params, heads=follows)  # each path's own task's
        u = lsoc_control(-grad_v[0] / network.lam, x, dynamics, noise)
        step_cost = 0.5 * ((u @ noise.control_weight) * u).sum(-1)
        if running_cost is not None:
            step_cost = step_cost + running_cost(x, t)
        active = n >= start
        cost = cost + torch.where(active, step_cost, 0.0) * dt
        x = torch.where(active.unsqueeze(-1), euler_maruyama_step(dynamics, x, t, u + noise_velocity[n], dt), x)
        states.append(x)
        controls.append(u)
    cost = cost + network.final_value(x, params)[follows, rows]
    paths = TrainingPaths(torch.stack(states).detach(), torch.stack(controls).detach(), z, times, start, params, follows)
    return cost, paths


def relative_entropy_loss(cost: Tensor, follows: Tensor, n_tasks: int, scale: Tensor, count: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The loss and its per-task parts ``(F,)``: each task's mean path cost over the paths that follow
    it, divided by the network's value scale (so its size means the same at any ``λ``). ``count (F,)``:
    the paths each task's sum is divided by (``None``: its paths here; a chunk passes the whole batch's)."""
    own = own_paths(follows, n_tasks).to(cost.dtype)
    count = own.sum(1).clamp_min(1) if count is None else count
    per_task = (own * cost).sum(1) / count / scale
    return per_task.sum(), per_task.detach()
