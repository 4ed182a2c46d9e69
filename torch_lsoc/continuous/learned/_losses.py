"""Path-space losses for a learned value, built on the pathwise LSOC identity (docs/math.md §1).

Along any path of ``dx = f dt + B(u dt + σ dw)``, Itô's formula and the value's PDE give, step by
step (Euler, left point),

    a_n = [q − ½ ‖σᵀBᵀ∇V‖²/λ − ∇VᵀB u] dt − ∇VᵀB σ Δw,       V(x_n, t_n) ≈ h(x_N) + Σ_{m≥n} a_m,

with an error that vanishes with ``dt`` for the true ``V`` *on every path*, not only on average.
Its mean, O(dt²) a step, adds up to an O(dt) error of the ``V`` the losses learn. With
``quadrature="trapezoid"`` the ``dt`` part is the mean of its values at both ends of the step
(the control ``u_n`` at both, as the path applied it): the mean error of the sum falls to O(dt²)
while the noise part stays left-point (Itô). Together with training paths simulated on substeps
(:mod:`._paths`) this removes the leading bias: on a damped oscillator at ``dt = 0.05`` the true
``V``'s mean residual over the path is 6.5 % of ``V(x_0)`` with the left point, 2.3 % with the
trapezoid and 0.07 % with the trapezoid on 10 substeps (docs/math.md §1; the tests measure it).

- ``"path"`` (default): the mean over every step ``n`` of every path of the squared residual
  ``R_n = h(x_N) + Σ_{m≥n} a_m − V_θ(x_n, t_n)`` (the BSDE residual from each point to the end).
  Only ``h`` at the end and ``∇V_θ`` along the path enter the sum, so the discretisation noise of
  ``R_n`` is that of the true process and does not depend on ``θ``.
- ``"log_variance"``: the variance over paths of ``R_n`` at each step (Nüsken & Richter): blind
  to a constant shift of ``V_θ``, which the built-in final condition fixes.
- ``"one_step"``: the squared one-step residual ``V_θ(x_{n+1}) − V_θ(x_n) + a_n`` (TD form). Each
  residual holds one Itô remainder only, but ``V_θ`` at the noisy next state carries the network's
  own second-order term into the gradient; measured, it learns slower than ``"path"`` (the docs
  give the comparison).

Gradients flow through ``V_θ`` and ``∇V_θ``, never through the sampled path. Every loss is divided
by the network's squared value scale, so its size means the same at any ``λ``. Shapes: ``F``
tasks, ``N`` steps, ``B`` paths.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._dynamics import ControlAffineSDE
from .._noise import ControlNoise
from ._paths import TrainingPaths

LOSSES = ("path", "log_variance", "one_step")
QUADRATURES = ("left", "trapezoid")


def check_quadrature(quadrature: str) -> str:
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    return quadrature


def step_terms(network, dynamics: ControlAffineSDE, noise: ControlNoise, running_cost, paths: TrainingPaths,
               quadrature: str = "left") -> tuple[Tensor, Tensor, Tensor]:
    """``V_θ (F, N, B)`` at every step, the increments ``a (F, N, B)`` (zero before a path's start)
    and the final costs ``h(x_N) (F, B)``; ``quadrature`` one of :data:`QUADRATURES` (the module's
    docstring says what each bounds)."""
    check_quadrature(quadrature)
    N, dt = paths.controls.shape[0], float(paths.times[1] - paths.times[0])
    ends = quadrature == "trapezoid"
    x, times = (paths.states, paths.times) if ends else (paths.states[:-1], paths.times[:-1])
    params = None if paths.params is None else paths.params.unsqueeze(0)
    value, grad_v = network.value_and_grad_unchecked(x, times.unsqueeze(-1), params)
    bt_grad = dynamics.control_adjoint(x, grad_v)  # Bᵀ∇V (F, N(+1), B, nu)
    scaled = bt_grad @ noise.sigma  # σᵀBᵀ∇V as rows
    q = running_cost(x, 0.0) if getattr(running_cost, "time_invariant", False) else (
        torch.stack([running_cost(x[n], float(times[n])) for n in range(x.shape[0])]) if running_cost is not None else 0.0)
    own = q - 0.5 * scaled.pow(2).sum(-1) / noise.lam  # the dt part without the control term
    if ends:
        # Step n's control at both of its ends: ½[g(x_n, u_n) + g(x_{n+1}, u_n)].
        own = own[:, :N] + own[:, 1:]
        drift = 0.5 * (own - ((bt_grad[:, :N] + bt_grad[:, 1:]) * paths.controls).sum(-1))
        value, scaled = value[:, :N], scaled[:, :N]
    else:
        drift = own - (bt_grad * paths.controls).sum(-1)
    increments = drift * dt - (scaled * paths.noise).sum(-1) * math.sqrt(dt)
    increments = torch.where(paths.active, increments, 0.0)
    return value, increments, network.final_value(paths.states[-1], paths.params)


def path_loss(kind: str, value: Tensor, increments: Tensor, final: Tensor, active: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    """The loss and its per-task parts ``(F,)``, from :func:`step_terms`; ``active (N, B)`` or, to take
    each task's part on its own paths only, ``(F, N, B)``."""
    weight = active.to(value.dtype).expand(value.shape)
    count = weight.sum((1, 2)).clamp_min(1)
    if kind == "one_step":
        following = torch.cat((value[:, 1:], final.unsqueeze(1)), dim=1)
        residual = following + increments - value
        per_task = (residual.pow(2) * weight).sum((1, 2)) / count
    else:
        to_go = final.unsqueeze(1) + increments.flip(1).cumsum(1).flip(1)
        residual = to_go - value
        if kind == "path":
            per_task = (residual.pow(2) * weight).sum((1, 2)) / count
        else:
            n_paths = weight.sum(2)  # (F, N) active paths per step
            mean = (residual * weight).sum(2) / n_paths.clamp_min(1)
            variance = ((residual - mean.unsqueeze(-1)).pow(2) * weight).sum(2)
            per_task = variance.sum(1) / count
    per_task = per_task / scale.pow(2)
    return per_task.sum(), per_task.detach()
