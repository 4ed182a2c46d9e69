"""The paper's unicycle UAV (§IV-B): state ``(x, y, v, φ)``, controls ``(a, ω)``.

``dx = v cos φ dt``, ``dy = v sin φ dt``, ``dv = a dt + σ dw₁``, ``dφ = ω dt + ν dw₂``: the noise
enters the control channels, so ``B = [[0, 0], [0, 0], [1, 0], [0, 1]]``.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as nnf
from torch import Tensor

from .._scratch import scratch
from .._validate import forward_tracked
from ..continuous import ControlAffineSDE

# On CPU the closed form wins where a step is small (measured against the step loop: 1.55× in
# float64 and 2.03× in float32 at 512 × 3 unicycles and 20 steps, 8.9× and 12.9× at 64 × 3 and 100
# steps) and stops winning in float64 at about 4000 unicycles per step (0.91–1.07× at 20 × 64 × 3
# and 25–100 steps; float32 still 1.14–2.16×): there both are bound by passes over memory, and the
# triangular matmuls' work grows with the horizon. Elsewhere kernel launches per step are what
# costs, so the closed form is used at any size.
CLOSED_FORM_MAX_ROWS = 2048


def _prefix_sums(T: int, dt: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(T+1, T+1)``: ``M @ (x_0, v_0, …, v_{T-1})`` is ``(x_0, x_0 + dt v_0, x_0 + dt (v_0 + v_1), …)``."""
    out = torch.tril(torch.full((T + 1, T + 1), dt, dtype=dtype, device=device))
    out[:, 0] = 1.0
    return out


# Cached for the eager closed form; a compile trace calls the uncached one (it would skip the cache, with a warning).
_prefix_sum_matrix = functools.lru_cache(maxsize=16)(_prefix_sums)


class Unicycle(ControlAffineSDE):
    """Unicycle kinematics with acceleration and turn-rate inputs; ``nx = 4``, ``nu = 2``.

    It holds no tensors, so it follows the dtype and device of the states it is given.
    """

    nx = 4
    nu = 2
    position_dims = (0, 1)

    def drift(self, x: Tensor, t: float) -> Tensor:
        """``(*B, 4) -> (*B, 4)``: ``(v cos φ, v sin φ, 0, 0)``."""
        speed, heading = x[..., 2], x[..., 3]
        zero = torch.zeros_like(speed)
        return torch.stack((speed * torch.cos(heading), speed * torch.sin(heading), zero, zero), dim=-1)

    def control_matrix(self, x: Tensor) -> Tensor:
        """``(*B, 4) -> (*B, 4, 2)``, constant."""
        b = x.new_zeros(4, 2)
        b[2, 0] = 1.0
        b[3, 1] = 1.0
        return b.expand(*x.shape[:-1], 4, 2)

    def apply_control(self, x: Tensor, v: Tensor) -> Tensor:
        """``(*B, 4), (*B, 2) -> (*B, 4)``: ``(0, 0, v_a, v_ω)``."""
        return nnf.pad(v, (2, 0))

    def control_adjoint(self, x: Tensor, g: Tensor) -> Tensor:
        """``(*B, 4), (*S, *B, 4) -> (*S, *B, 2)``: the speed and heading components of ``g``."""
        return g[..., 2:]

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        """``(*B, 4), (*B, 2) -> (*B, 4)``: ``(v cos φ, v sin φ, a, ω)`` in one stack (the hot path)."""
        speed, heading = x[..., 2], x[..., 3]
        return torch.stack((speed * torch.cos(heading), speed * torch.sin(heading), v[..., 0], v[..., 1]), dim=-1)

    def integrate(self, x0: Tensor, controls: Tensor, t0: float, dt: float) -> Tensor:
        """The Euler–Maruyama horizon in closed form: ``(*B, 4), (T, *B, 2) -> (T+1, *B, 4)``.

        Speed and heading are driven by the controls alone, so their states are prefix sums
        ``x_0 + dt Σ_{s<n} v_s``: one matmul of ``(x_0, v_0, …, v_{T-1})`` with a lower-triangular
        matrix. The positions are then prefix sums of ``dt · v_n (cos φ_n, sin φ_n)``: one more such
        matmul of the start position and the per-step increments. That replaces ``T``
        steps of several small ops each (the step loop's states to rounding: the sums are grouped
        differently).
        """
        T, batch = controls.shape[0], controls.shape[1:-1]
        if torch.compiler.is_compiling():
            return _closed_form(x0.expand(*batch, 4), controls, dt)
        differentiable = (torch.is_grad_enabled() and (x0.requires_grad or controls.requires_grad)) or forward_tracked(x0, controls)
        # Under autograd (reverse or forward mode, torch.func's transforms included) the step loop,
        # which autograd can differentiate: the closed form writes its cos and sin with out=, which
        # autograd refuses.
        if differentiable or (controls.device.type == "cpu" and math.prod(batch) > CLOSED_FORM_MAX_ROWS):
            return super().integrate(x0, controls, t0, dt)
        prefix = _prefix_sum_matrix(T, float(dt), controls.dtype, controls.device)
        x0 = x0.expand(*batch, 4)
        like = (controls.dtype, controls.device)
        # Planar, (T+1, 2, *batch), so that cos and sin read and write contiguous rows: with speed
        # and heading interleaved in the state (stride 2 and 4), the whole integration took 1.46× as
        # long (512 × 3 unicycles, 20 steps, float64, 2 threads; the same numbers). The positions'
        # prefix sums take only their own two columns (0.91× the time of all four).
        # The temporaries are kept buffers (torch_lsoc._scratch): fresh, they were most of the
        # control update's page faults.
        drive = scratch("unicycle.drive", (T + 1, 2, *batch), *like)  # (speed, heading) at 0, then (a, ω) of each step
        drive[0] = x0[..., 2:].movedim(-1, 0)
        drive[1:] = controls.movedim(-1, 1)
        speed_heading = torch.mm(prefix, drive.view(T + 1, -1), out=scratch("unicycle.speed_heading", (T + 1, drive[0].numel()), *like))
        speed_heading = speed_heading.view(T + 1, 2, *batch)
        # The position at 0, then (v cos φ, v sin φ) of each step, in the drive's buffer (read only by
        # the first product): one cache-sized buffer fewer for a call that follows other work.
        turn = drive
        turn[0] = x0[..., :2].movedim(-1, 0)
        torch.cos(speed_heading[:T, 1], out=turn[1:, 0])
        torch.sin(speed_heading[:T, 1], out=turn[1:, 1])
        turn[1:] *= speed_heading[:T, :1]
        positions = torch.mm(prefix, turn.view(T + 1, -1), out=scratch("unicycle.positions", (T + 1, turn[0].numel()), *like))
        states = x0.new_empty(T + 1, *batch, 4)
        states[..., :2] = positions.view(T + 1, 2, *batch).movedim(1, -1)
        states[..., 2:] = speed_heading.movedim(1, -1)
        return states

    def __repr__(self) -> str:
        return "Unicycle()"


def _closed_form(x0: Tensor, controls: Tensor, dt: float) -> Tensor:
    """:meth:`Unicycle.integrate`'s closed form in plain functional operations, for a
    ``torch.compile`` trace (which fuses them; the eager form's ``out=`` writes and kept buffers are
    for op-at-a-time execution): ``(*B, 4), (T, *B, 2) -> (T+1, *B, 4)``, the same sums. Planar, as
    the eager form, so that the compiled ``cos`` and ``sin`` run vectorised over contiguous rows
    (interleaved, the compiler called the scalar ``std::cos``: 1.8 against 1.1 ms an update)."""
    T, batch = controls.shape[0], controls.shape[1:-1]
    prefix = _prefix_sums(T, dt, controls.dtype, controls.device)
    drive = torch.cat((x0[..., 2:].movedim(-1, 0).unsqueeze(0), controls.movedim(-1, 1)))  # (T+1, 2, *B)
    speed_heading = (prefix @ drive.flatten(1)).view(T + 1, 2, *batch)
    speed, heading = speed_heading[:T, 0], speed_heading[:T, 1]
    turn = torch.cat((x0[..., :2].movedim(-1, 0).unsqueeze(0), torch.stack((speed * torch.cos(heading), speed * torch.sin(heading)), 1)))
    positions = (prefix @ turn.flatten(1)).view(T + 1, 2, *batch)
    return torch.cat((positions, speed_heading), dim=1).movedim(1, -1)
