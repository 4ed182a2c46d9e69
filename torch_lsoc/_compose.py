"""Composition of solved tasks, in log space; shared by the discrete and continuous settings.

Shapes: ``F`` component tasks, ``d`` stacked target coordinates, ``B`` any batch of states.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._validate import as_float


def kernel_log_weights(component_targets: Tensor, new_target: Tensor, precision) -> Tensor:
    """Normalised log kernel weights ``log w̃ (F,)`` of the components for a new target.

    ``w̄_f = exp(-½ (x^d - x^{d,f})ᵀ P (x^d - x^{d,f}))`` with diagonal *precision* ``P``
    (large = narrow kernel), normalised with ``log_softmax`` so that weights like e⁻⁹⁶ survive
    in float32.

    Args:
        component_targets: ``(F, d)`` stacked targets of the components.
        new_target: ``(d,)`` stacked target of the new task.
        precision: a positive scalar or a ``(d,)`` diagonal.
    """
    targets = as_float("component_targets", component_targets)
    new = as_float("new_target", new_target, targets.dtype, targets.device)
    if targets.ndim != 2 or targets.shape[0] == 0:
        raise ValueError(f"component_targets must be (F, d) with F >= 1, got shape {tuple(targets.shape)}")
    if new.shape != targets.shape[1:]:
        raise ValueError(f"new_target must be ({targets.shape[1]},) to match component_targets, got {tuple(new.shape)}")
    for name, value in (("component_targets", targets), ("new_target", new)):
        if not bool(torch.isfinite(value).all()):
            index = tuple(int(i) for i in (~torch.isfinite(value)).nonzero()[0])
            raise ValueError(f"{name} must be finite, got {value[index].item()} at index {index}")
    prec = as_float("precision", precision, targets.dtype, targets.device)
    if prec.ndim not in (0, 1) or (prec.ndim == 1 and prec.shape != new.shape):
        raise ValueError(f"precision must be a scalar or ({new.shape[0]},), got shape {tuple(prec.shape)}")
    if not bool(torch.isfinite(prec).all()) or bool((prec <= 0).any()):
        raise ValueError(f"precision must be finite and positive, got {prec.tolist()}")
    log_w_bar = -0.5 * ((new - targets) ** 2 * prec).sum(-1)
    return torch.log_softmax(log_w_bar, dim=0)


def kernel_weights(component_targets: Tensor, new_target: Tensor, precision) -> Tensor:
    """Normalised kernel weights ``w̃ (F,)``; see :func:`kernel_log_weights` (prefer it in float32)."""
    return kernel_log_weights(component_targets, new_target, precision).exp()


def _check_log_weights(log_values: Tensor, log_weights: Tensor) -> Tensor:
    if log_weights.ndim != 1 or log_weights.shape[0] != log_values.shape[0]:
        raise ValueError(
            f"log_weights must be (F,) = ({log_values.shape[0]},) to match the components, got {tuple(log_weights.shape)}"
        )
    log_weights = as_float("log_weights", log_weights, log_values.dtype, log_values.device)
    return log_weights.reshape((-1,) + (1,) * (log_values.ndim - 1))


def compose_log_z(log_z: Tensor, log_weights: Tensor) -> Tensor:
    """Composite ``log Z = logsumexp_f(log w_f + log Z^f)``: ``(F, *S) -> (*S)``.

    Exact for the composite final cost (the Bellman equation is linear in ``Z``).
    """
    return torch.logsumexp(_check_log_weights(log_z, log_weights) + log_z, dim=0)


def compose_final_cost(final_costs: Tensor, log_weights: Tensor, lam: float = 1.0) -> Tensor:
    """Composite final cost ``h = -λ log Σ_f w_f exp(-h^f/λ)``: ``(F, *S) -> (*S)``."""
    return -lam * torch.logsumexp(_check_log_weights(final_costs, log_weights) - final_costs / lam, dim=0)


def one_hot_log_weights(n_tasks: int, task: int, like: Tensor) -> Tensor:
    """``(F,)`` log-weights that keep task ``task`` alone (0 there, ``-inf`` elsewhere), in ``like``'s
    dtype and device: composing with them gives that component back."""
    out = torch.full((n_tasks,), -torch.inf, dtype=like.dtype, device=like.device)
    out[task] = 0.0
    return out


def mixing_weights(log_values: Tensor, log_weights: Tensor) -> Tensor:
    """Per-state mixing weights ``W_f = softmax_f(log w_f + log_values^f)``: ``(F, *B) -> (F, *B)``.

    ``log_values`` is ``log G[Z^f]`` in discrete time (Theorem 1) and ``log Z^f(x, t)`` in
    continuous time (Theorem 2).
    """
    return torch.softmax(_check_log_weights(log_values, log_weights) + log_values, dim=0)


def log_mixing_weights(log_values: Tensor, log_weights: Tensor) -> Tensor:
    """``log W_f = log_softmax_f(log w_f + log_values^f)``: ``(F, *B) -> (F, *B)``; keeps weights
    that :func:`mixing_weights` would underflow to 0."""
    return torch.log_softmax(_check_log_weights(log_values, log_weights) + log_values, dim=0)


def compose_controls(controls: Tensor, log_values: Tensor, log_weights: Tensor) -> Tensor:
    """Composite continuous control ``u = Σ_f W_f u^f``.

    Args:
        controls: ``(F, *B, nu)`` component controls.
        log_values: ``(F, *B)`` component ``log Z^f`` at the same states and times.
        log_weights: ``(F,)`` log task weights.
    Returns:
        ``(*B, nu)``.
    """
    if controls.shape[:-1] != log_values.shape:
        raise ValueError(
            f"controls (F, *B, nu) must match log_values (F, *B): got {tuple(controls.shape)} and {tuple(log_values.shape)}"
        )
    weights = mixing_weights(log_values, log_weights)
    return (weights.unsqueeze(-1) * controls).sum(0)
