"""Closed-form oracles (DESIGN §4) and sampling-error helpers for the continuous-time tests."""


import torch

F64 = torch.float64


def brownian_log_z(x, goal, alpha, sigma, lam, tau):
    """DESIGN §4: ``log Z`` of ``dx = σ dw`` in R^n with ``h = (α/2)‖x − g‖²``, ``τ = T − t``."""
    n = x.shape[-1]
    s = lam + alpha * sigma**2 * tau
    return -(n / 2) * torch.log(torch.as_tensor(s / lam, dtype=x.dtype)) - alpha * ((x - goal) ** 2).sum(-1) / (2 * s)


def brownian_control(x, goal, alpha, sigma, lam, tau):
    """DESIGN §4: ``u* = −σ²α(x − g)/(λ + ασ²τ)``."""
    return -(sigma**2) * alpha * (x - goal) / (lam + alpha * sigma**2 * tau)


def log_z_standard_error(log_sample_weights):
    """Delta-method standard error of ``log Ẑ``: ``sqrt((K/ESS − 1)/K)``, from the normalised weights."""
    K = log_sample_weights.shape[-1]
    inv_ess = torch.exp(torch.logsumexp(2 * log_sample_weights, -1))
    return torch.sqrt((K * inv_ess - 1).clamp_min(0) / K)


def control_standard_error(log_sample_weights, first_controls, control):
    """Standard error of the self-normalised estimate ``Σ_k w_k v_k``: ``sqrt(Σ_k w_k² (v_k − u)²)``.

    ``log_sample_weights (F, K)``, ``first_controls (K, nu)``, ``control (F, nu)`` -> ``(F, nu)``.
    """
    w2 = torch.exp(2 * log_sample_weights).unsqueeze(-1)
    return torch.sqrt((w2 * (first_controls.unsqueeze(0) - control.unsqueeze(1)) ** 2).sum(1))
