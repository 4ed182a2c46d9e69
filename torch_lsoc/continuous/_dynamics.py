"""Control-affine Itô dynamics ``dx = f(x, t) dt + B(x) (u dt + σ dw)`` and the linear SDE.

Shapes: ``B`` any leading batch (e.g. ``(K,)`` rollouts or ``(E, K)``), ``nx``/``nu`` state and
control dimensions. Models accept any leading batch and broadcast over it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._validate import TensorHolder, as_float, check_finite, check_shape


class ControlAffineSDE(TensorHolder):
    """Base class: subclasses set ``nx``, ``nu`` and implement :meth:`drift` and :meth:`control_matrix`.

    The noise ``σ`` is not part of the model: the controller's model noise lives in
    :class:`~torch_lsoc.continuous._noise.ControlNoise`, the plant's disturbance in the simulation.
    """

    nx: int
    nu: int

    def drift(self, x: Tensor, t: float) -> Tensor:
        """Passive drift ``f(x, t)``: ``(*B, nx) -> (*B, nx)``."""
        raise NotImplementedError

    def control_matrix(self, x: Tensor) -> Tensor:
        """Control matrix ``B(x)``: ``(*B, nx) -> (*B, nx, nu)``."""
        raise NotImplementedError

    def apply_control(self, x: Tensor, v: Tensor) -> Tensor:
        """``B(x) v``: ``(*B, nx), (*B, nu) -> (*B, nx)``. Subclasses override it with a cheaper form."""
        return (self.control_matrix(x) @ v.unsqueeze(-1)).squeeze(-1)

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        """``f(x, t) + B(x) v``: ``(*B, nx), (*B, nu) -> (*B, nx)``; the Euler–Maruyama step's hot path."""
        return self.drift(x, t) + self.apply_control(x, v)


class LinearSDE(ControlAffineSDE):
    """``dx = A x dt + B (u dt + σ dw)`` with constant ``A (nx, nx)`` and ``B (nx, nu)``.

    With ``A = 0`` and ``B = I`` it is Brownian motion (see :meth:`brownian`); the oracles of the
    tests (closed-form Brownian, Riccati) use it.
    """

    def __init__(self, A, B, *, dtype=None, device=None):
        self.A = as_float("A", A, dtype, device)
        self.B = as_float("B", B, self.A.dtype, self.A.device)
        if self.A.ndim != 2 or self.A.shape[0] != self.A.shape[1]:
            raise ValueError(f"A must be square (nx, nx), got shape {tuple(self.A.shape)}")
        self.nx = self.A.shape[0]
        if self.B.ndim != 2:
            raise ValueError(f"B must be (nx, nu) = ({self.nx}, nu), got shape {tuple(self.B.shape)}")
        check_shape("B", self.B, (self.nx, None), f" to match A ({self.nx}, {self.nx})")
        check_finite("A", self.A)
        check_finite("B", self.B)
        self.nu = self.B.shape[1]

    @classmethod
    def brownian(cls, n: int, *, dtype=None, device=None) -> LinearSDE:
        """Brownian motion in ``R^n``: ``A = 0``, ``B = I``."""
        eye = torch.eye(n, dtype=dtype or torch.get_default_dtype(), device=device)
        return cls(torch.zeros_like(eye), eye)

    def drift(self, x: Tensor, t: float) -> Tensor:
        return x @ self.A.T

    def control_matrix(self, x: Tensor) -> Tensor:
        return self.B.expand(*x.shape[:-1], self.nx, self.nu)

    def apply_control(self, x: Tensor, v: Tensor) -> Tensor:
        return v @ self.B.T

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        return x @ self.A.T + v @ self.B.T

    def __repr__(self) -> str:
        return f"LinearSDE(nx={self.nx}, nu={self.nu})"
