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

With ``ito_correction``, each step's increment also loses a mean-zero estimate of its Itô
remainder ``c_n = ½(ξᵀ∇²V_θ ξ − tr(∇²V_θ BσσᵀBᵀ) dt)``, ``ξ = BσΔw``, with the network's own
Hessian at the step's left end (forward-mode products, no parameter gradient). For the true ``V``
that remainder is most of ``R_n`` (a variance of order ``dt²`` a step, ``dt`` over the rest of a
path: noise the loss would otherwise have to average out); ``c_n`` has mean zero given ``x_n`` for any Hessian it uses, so the
losses keep their minimiser and lose that noise. What is left of the true ``V``'s residual is
noise of order dt^1.5 a step (the parts of the drift and of the trapezoid's far end that are
linear in the step's noise), so the loss's floor falls as dt², against dt without the correction
(tests/continuous/learned/test_quadrature.py). It costs forward-mode Hessian-vector products:
one per noise channel up to :data:`ITO_EXACT_CHANNELS` channels (the remainder exactly), two
above (along ``ξ`` and along ``Bσr`` for a Rademacher probe ``r``: the trace estimate is exact on
the diagonal of ``σᵀBᵀ∇²VBσ``, so only its off-diagonal part stays in the loss). The final cost
must give its gradient in closed form (``value_and_grad``): one from autograd is detached, and
the Hessian would miss its part (mean zero still, but on the additive form ``h + τ/t_f·s·N``,
where ``∇²h`` is most of ``∇²V``, a poor estimate that adds noise instead of removing it).

Gradients flow through ``V_θ`` and ``∇V_θ``, never through the sampled path. Every loss is divided
by the network's squared value scale, so its size means the same at any ``λ``. Shapes: ``F``
tasks, ``N`` steps, ``B`` paths.
"""

from __future__ import annotations

import math
import warnings

import torch
import torch.autograd.forward_ad as fwad
from torch import Tensor

from .._dynamics import ControlAffineSDE
from .._noise import ControlNoise
from ._paths import TrainingPaths
from ._value import own_rows

LOSSES = ("path", "log_variance", "one_step")
QUADRATURES = ("left", "trapezoid")
# Up to this many noise channels the Itô remainder is formed exactly (module docstring).
ITO_EXACT_CHANNELS = 2


def check_quadrature(quadrature: str) -> str:
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    return quadrature


def step_terms(network, dynamics: ControlAffineSDE, noise: ControlNoise, running_cost, paths: TrainingPaths,
               quadrature: str = "left", ito_correction: bool = False,
               generator: torch.Generator | None = None, own_only: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """``V_θ (F, N, B)`` at every step, the increments ``a (F, N, B)`` (zero before a path's start)
    and the final costs ``h(x_N) (F, B)``; ``quadrature`` one of :data:`QUADRATURES` (the module's
    docstring says what each bounds); ``ito_correction``: the increments less :func:`ito_remainders`
    (whose probes, above :data:`ITO_EXACT_CHANNELS` channels, come from ``generator``).

    ``own_only``: for a loss taken on each path's own task only (``paths.follows``), the network is
    evaluated for that task alone (at three tasks, a third of its input gradient's work) and each of the three is
    ``(1, N, B)``, path ``b``'s entries those of task ``follows_b``; they broadcast against an
    ``(F, N, B)`` own-paths mask in :func:`path_loss`."""
    check_quadrature(quadrature)
    N, dt = paths.controls.shape[0], float(paths.times[1] - paths.times[0])
    ends = quadrature == "trapezoid"
    x, times = (paths.states, paths.times) if ends else (paths.states[:-1], paths.times[:-1])
    params = None if paths.params is None else paths.params.unsqueeze(0)
    heads = paths.follows if own_only else None
    value, grad_v = network.value_and_grad_unchecked(x, times.unsqueeze(-1), params, heads=heads)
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
    if ito_correction:
        remainders = ito_remainders(network, dynamics, noise, paths.states[:-1], paths.times[:-1].unsqueeze(-1), params,
                                    paths.noise, dt, generator)
        if heads is not None:  # each path's own task's
            remainders = own_rows(remainders, None, heads)[0]
        increments = increments - remainders
    increments = torch.where(paths.active, increments, 0.0)
    final = network.final_value(paths.states[-1], paths.params)
    if heads is not None:
        final = own_rows(final, None, heads)[0]
    return value, increments, final


def hessian_vector_products(network, x: Tensor, t: Tensor, params: Tensor | None, directions: Tensor) -> Tensor:
    """``∇²V_θ d (F, D, *B, nx)`` at states ``x (*B, nx)`` along ``directions (D, *B, nx)``, by forward-mode
    differentiation of the network's input gradient; no parameter gradient."""
    with warnings.catch_warnings():
        # torch's first forward-mode use scripts its own decompositions with the deprecated
        # torch.jit.script: a warning about torch, not about anything of the caller's.
        warnings.filterwarnings("ignore", message="`torch.jit.script` is deprecated", category=DeprecationWarning)
        with torch.no_grad(), fwad.dual_level():
            dual = fwad.make_dual(x.expand_as(directions).contiguous(), directions.contiguous())
            _, grad_v = network.value_and_grad_unchecked(dual, t, params)
            tangent = fwad.unpack_dual(grad_v).tangent
    # No tangent: the gradient does not depend on the state (e.g. an untrained network on a linear h).
    return torch.zeros_like(grad_v) if tangent is None else tangent


def ito_remainders(network, dynamics: ControlAffineSDE, noise: ControlNoise, x: Tensor, t: Tensor, params: Tensor | None,
                   z: Tensor, dt: float, generator: torch.Generator | None = None) -> Tensor:
    """``(F, N, B)`` mean-zero estimates of each step's Itô remainder ``½(ξᵀ∇²V_θ ξ − tr(∇²V_θ BσσᵀBᵀ) dt)``,
    ``ξ = Bσ√dt z``, at the left states ``x (N, B, nx)``, times ``t`` and standard-normal increments
    ``z (N, B, nu)`` (the module's docstring says how they are formed)."""
    nu = noise.nu
    exact = nu <= ITO_EXACT_CHANNELS
    if exact:  # each channel on its own: M = σᵀBᵀ∇²VBσ, and the remainder ½ dt (zᵀMz − tr M) exactly
        drives = torch.eye(nu, dtype=z.dtype, device=z.device).reshape(nu, 1, 1, nu).expand(nu, *z.shape)
    else:  # the step's own noise, and a Rademacher probe for the trace
        probe = torch.randint(0, 2, z.shape, generator=generator, device=z.device).to(z.dtype).mul_(2).sub_(1)
        drives = torch.stack([z, probe])
    directions = dynamics.apply_control(x.expand(drives.shape[0], *x.shape), drives @ noise.sigma.T)  # Bσ·drive (D, N, B, nx)
    products = hessian_vector_products(network, x, t, params, directions)  # (F, D, N, B, nx)
    if exact:
        m = (products.unsqueeze(1) * directions.unsqueeze(1)).sum(-1)  # (F, nu, nu, N, B): M_ij = b_iᵀ H b_j
        quadratic = torch.einsum("nbi,fijnb,nbj->fnb", z, m, z)
        return 0.5 * dt * (quadratic - torch.diagonal(m, dim1=1, dim2=2).sum(-1))
    forms = (products * directions).sum(-1)  # (F, 2, N, B)
    return 0.5 * dt * (forms[:, 0] - forms[:, 1])


def path_loss(kind: str, value: Tensor, increments: Tensor, final: Tensor, active: Tensor, scale: Tensor,
              count: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The loss and its per-task parts ``(F,)``, from :func:`step_terms`; ``active (N, B)`` or, to take
    each task's part on its own paths only, ``(F, N, B)``. ``count (F,)``: what each task's sum is divided
    by (``None``: its active steps here; a chunk of a batch passes the whole batch's, so that the
    chunks' losses add up to the batch's; not for the log-variance loss, which centres each step
    over the batch). Terms of ``step_terms(..., own_only=True)`` (``(1, N, B)``) take the ``(F, N, B)`` mask."""
    shape = torch.broadcast_shapes(value.shape, active.shape)
    value, increments, final = value.expand(shape), increments.expand(shape), final.expand(shape[0], shape[2])
    weight = active.to(value.dtype).expand(shape)
    if count is None:
        count = weight.sum((1, 2)).clamp_min(1)
    elif kind == "log_variance":
        raise ValueError("the log-variance loss centres each step over the whole batch: it cannot be summed over chunks")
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
