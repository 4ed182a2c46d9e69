"""The controller's model noise ``σ`` and temperature ``λ``; the LSOC control weight ``R = λ(σσᵀ)⁻¹``."""

from __future__ import annotations

import torch

from .._validate import TensorHolder, as_float, check_positive_float, check_shape, noise_matrix


class ControlNoise(TensorHolder):
    """Model noise of a controller, entering the control channels: ``B(x)(u dt + σ dw)``.

    This is the controller's exploration noise. The plant's physical disturbance is a separate
    parameter of the simulation (:func:`~torch_lsoc.continuous._closed_loop.run_team`).

    Args:
        sigma: ``(nu,)`` per-channel noise or a non-singular ``(nu, nu)`` matrix ``σ``.
        lam: temperature ``λ > 0``.
        control_weight: optional ``R (nu, nu)``; when given it must satisfy the LSOC condition
            ``λ R⁻¹ = σσᵀ`` (checked once, here, to relative tolerance ``rtol``). When omitted,
            ``R = λ (σσᵀ)⁻¹``.
        dtype, device: for ``sigma`` given as numbers.

    Attributes:
        sigma ``(nu, nu)``, covariance ``σσᵀ (nu, nu)``, control_weight ``R (nu, nu)``, lam, nu,
        diagonal (whether ``σ`` is diagonal) and sigma_diagonal ``(nu,)``.
    """

    def __init__(self, sigma, lam: float = 1.0, control_weight=None, *, rtol: float = 1e-6, dtype=None, device=None):
        self.lam = check_positive_float("lam", lam)
        raw = as_float("sigma", sigma, dtype, device)
        if raw.ndim not in (1, 2):
            raise ValueError(f"sigma must be (nu,) per channel or (nu, nu), got shape {tuple(raw.shape)}")
        nu = raw.shape[0]
        if nu == 0:
            raise ValueError("sigma has no control channel (shape (0,)): give at least one noise scale")
        # Private copies of σ and R: σσᵀ, R and Rσ are derived from them once, here, so a later
        # in-place change of the caller's tensors must not reach the rollouts' σ alone.
        self.sigma = noise_matrix("sigma", raw, nu).clone()
        self.nu = nu
        self.covariance = self.sigma @ self.sigma.T
        if control_weight is None:
            self.control_weight = self.lam * torch.linalg.inv(self.covariance)
        else:
            weight = as_float("control_weight", control_weight, self.sigma.dtype, self.sigma.device)
            check_shape("control_weight R", weight, (nu, nu))
            product = weight @ self.covariance / self.lam
            error = (product - torch.eye(nu, dtype=weight.dtype, device=weight.device)).abs().max().item()
            if not error <= rtol:
                raise ValueError(
                    f"LSOC condition λR⁻¹ = σσᵀ violated: R σσᵀ / λ differs from the identity by {error:.3g} "
                    f"(tolerance {rtol:g}); R = {weight.tolist()}, σσᵀ = {self.covariance.tolist()}, λ = {self.lam}"
                )
            self.control_weight = weight.clone()
        # R σ, used by the Girsanov term ûᵀRσ dw of every rollout step.
        self.weight_sigma = self.control_weight @ self.sigma
        # A diagonal σ (the usual per-channel case) lets rollouts scale noise elementwise, without a matmul.
        self.sigma_diagonal = torch.diagonal(self.sigma).clone()
        self.diagonal = bool(torch.equal(self.sigma, torch.diag(self.sigma_diagonal)))

    def __repr__(self) -> str:
        return f"ControlNoise(nu={self.nu}, lam={self.lam}, sigma_diag={torch.diagonal(self.sigma).tolist()})"
