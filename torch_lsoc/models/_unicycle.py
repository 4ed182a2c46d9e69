"""The paper's unicycle UAV (§IV-B): state ``(x, y, v, φ)``, controls ``(a, ω)``.

``dx = v cos φ dt``, ``dy = v sin φ dt``, ``dv = a dt + σ dw₁``, ``dφ = ω dt + ν dw₂``: the noise
enters the control channels, so ``B = [[0, 0], [0, 0], [1, 0], [0, 1]]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf
from torch import Tensor

from ..continuous import ControlAffineSDE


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

    def __repr__(self) -> str:
        return "Unicycle()"
