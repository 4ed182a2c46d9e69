"""Control-affine Itô dynamics ``dx = f(x, t) dt + B(x) (u dt + σ dw)`` and the linear SDE.

Shapes: ``B`` any leading batch (e.g. ``(K,)`` rollouts or ``(E, K)``), ``nx``/``nu`` state and
control dimensions. Models accept any leading batch and broadcast over it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._validate import TensorHolder, as_float, check_finite, check_shape, untracked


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

    def control_adjoint(self, x: Tensor, g: Tensor) -> Tensor:
        """``B(x)ᵀ g``: ``(*B, nx), (*S, *B, nx) -> (*S, *B, nu)`` (leading task axes broadcast); the
        control of a gradient. Subclasses override it with a cheaper form."""
        return (self.control_matrix(x).transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1)

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        """``f(x, t) + B(x) v``: ``(*B, nx), (*B, nu) -> (*B, nx)``; the Euler–Maruyama step's hot path."""
        return self.drift(x, t) + self.apply_control(x, v)

    def integrate(self, x0: Tensor, controls: Tensor, t0: float, dt: float) -> Tensor:
        """Euler–Maruyama over a whole open-loop horizon: ``x_{n+1} = x_n + (f(x_n, t_n) + B(x_n) v_n) dt``.

        ``x0 (*B, nx)`` (broadcast to the controls' batch), ``controls (T, *B, nu)`` the applied
        ``v = u + σΔw/dt`` -> ``states (T+1, *B, nx)``. This is the step loop; a model whose
        horizon has a closed form overrides it with a few passes over all ``T`` steps at once
        (the same states to rounding), which on small states is many times faster than ``T`` steps.
        """
        T = controls.shape[0]
        x = x0.expand(*controls.shape[1:-1], self.nx)
        velocity = self.velocity(x, t0, controls[0]) if T else None
        if velocity is not None and not untracked(velocity):
            # The first step has a graph (to x0, the controls or the model's parameters) or a
            # forward-mode tangent: out= is not differentiable, so the steps are collected and stacked.
            path = [x, torch.add(x, velocity, alpha=dt)]
            for n in range(1, T):
                path.append(torch.add(path[n], self.velocity(path[n], t0 + n * dt, controls[n]), alpha=dt))
            return torch.stack(path)
        states = x.new_empty(T + 1, *x.shape)
        states[0] = x
        for n in range(T):
            step = velocity if n == 0 else self.velocity(states[n], t0 + n * dt, controls[n])
            torch.add(states[n], step, alpha=dt, out=states[n + 1])
        return states


# The closed form of a linear horizon is one matmul with a ((T+1)·nx, nx + T·nu) transfer matrix:
# about T/2 times the step loop's flops, so it is used where the states are small (there the loop's
# per-step overhead is what costs).
LINEAR_CLOSED_FORM_MAX_STATES = 256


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

    def control_adjoint(self, x: Tensor, g: Tensor) -> Tensor:
        return g @ self.B

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        return x @ self.A.T + v @ self.B.T

    def integrate(self, x0: Tensor, controls: Tensor, t0: float, dt: float) -> Tensor:
        """The horizon in one matmul: ``x_n = Mⁿ x_0 + Σ_{s<n} M^{n-1-s} B v_s dt`` with ``M = I + A dt``
        (the step loop's states to rounding); the step loop where ``(T+1)·nx`` is large."""
        T = controls.shape[0]
        # In a torch.compile trace, the step loop: the compiler fuses its steps, where tracing the
        # transfer matrix's block-by-block construction took most of a minute to compile.
        if (T + 1) * self.nx > LINEAR_CLOSED_FORM_MAX_STATES or torch.compiler.is_compiling():
            return super().integrate(x0, controls, t0, dt)
        transfer = self._transfer(T, float(dt))  # ((T+1)·nx, nx + T·nu)
        batch = controls.shape[1:-1]
        inputs = torch.cat((x0.expand(*batch, self.nx), controls.movedim(0, -2).flatten(-2)), dim=-1)
        return (inputs @ transfer.T).unflatten(-1, (T + 1, self.nx)).movedim(-2, 0)

    def _transfer(self, T: int, dt: float) -> Tensor:
        # Keyed on the very A and B tensors and their version counters, not only T and dt: a copy
        # made by .to(), a reassigned sde.A or an in-place change of A or B (the caller's tensor
        # itself, or an optimizer step) must not get the old dynamics' states. A transfer matrix
        # built from A or B under autograd is not kept (a second backward would go through its graph),
        # nor one from inference tensors (they have no version counter to key on). One built under
        # inference mode is an inference tensor itself, which autograd cannot save: keyed on the mode too.
        A, B = self.A, self.B
        cacheable = not (A.is_inference() or B.is_inference()
                         or (torch.is_grad_enabled() and (A.requires_grad or B.requires_grad)))
        key = (T, dt, A._version, B._version, torch.is_inference_mode_enabled()) if cacheable else None
        cached = getattr(self, "_transfer_cache", None)
        if key is not None and cached is not None and cached[0] is A and cached[1] is B and cached[2] == key:
            return cached[3]
        nx, nu = self.nx, self.nu
        M = torch.eye(nx, dtype=self.A.dtype, device=self.A.device) + self.A * dt
        powers = [torch.eye(nx, dtype=self.A.dtype, device=self.A.device)]
        for _ in range(T):
            powers.append(M @ powers[-1])
        drive = [P @ self.B * dt for P in powers]  # M^k B dt
        transfer = self.A.new_zeros((T + 1) * nx, nx + T * nu)
        for n in range(T + 1):
            rows = slice(n * nx, (n + 1) * nx)
            transfer[rows, :nx] = powers[n]
            for s in range(n):
                transfer[rows, nx + s * nu: nx + (s + 1) * nu] = drive[n - 1 - s]
        if key is not None:
            self._transfer_cache = (A, B, key, transfer)
        return transfer

    def __repr__(self) -> str:
        return f"LinearSDE(nx={self.nx}, nu={self.nu})"
