"""Composition of solved tasks, in log space; shared by the discrete and continuous settings.

Shapes: ``F`` component tasks, ``d`` stacked target coordinates, ``B`` any batch of states.
Log task weights ``(F,)`` are each finite or ``-inf`` (a task left out), not all ``-inf``: a NaN
or ``+inf`` weight, which would make every composite value NaN, is a ``ValueError``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._validate import as_float, check_positive_float, check_shape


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
    if not bool(torch.isfinite(log_w_bar).any()):
        # Every kernel value underflowed from an infinite exponent: log_softmax would be NaN.
        raise ValueError(
            f"the kernel exponents ½ (x^d - x^(d,f))ᵀ P (x^d - x^(d,f)) overflow {targets.dtype} for all {targets.shape[0]} components: "
            "use a smaller precision or rescale the targets"
        )
    return torch.log_softmax(log_w_bar, dim=0)


def kernel_weights(component_targets: Tensor, new_target: Tensor, precision) -> Tensor:
    """Normalised kernel weights ``w̃ (F,)``; see :func:`kernel_log_weights` (prefer it in float32)."""
    return kernel_log_weights(component_targets, new_target, precision).exp()


def check_log_weights(log_weights, n_tasks: int, dtype=None, device=None) -> Tensor:
    """``log_weights`` as ``(F,)`` log task weights, each finite or ``-inf`` (a task left out, as
    one-hot weights do) and not all ``-inf``; numbers and lists take ``dtype`` and ``device``."""
    out = as_float("log_weights", log_weights, dtype, device)
    check_shape("log_weights", out, (n_tasks,), " (one per component task)")
    # The largest weight is finite exactly when none is NaN or +inf and not all are -inf: one
    # reduction and one sync, as these run at every call.
    if out.numel() == 0 or not math.isfinite(out.max().item()):
        allowed = torch.isfinite(out) | torch.isneginf(out)
        if not bool(allowed.all()):
            task = int((~allowed).nonzero()[0, 0])
            raise ValueError(f"log_weights must be finite or -inf (a task left out), got {out[task].item()} for task {task}")
        raise ValueError(f"log_weights are -inf for all {n_tasks} tasks: the composite needs a task of positive weight")
    return out


def _check_log_weights(log_values: Tensor, log_weights, checked: bool) -> Tensor:
    """:func:`check_log_weights` against ``log_values (F, ...)`` (skipped where ``checked``: weights
    a caller checked once, e.g. a controller's, not at every step), shaped to broadcast over it."""
    if not checked:
        log_weights = check_log_weights(log_weights, log_values.shape[0], log_values.dtype, log_values.device)
    return log_weights.reshape((-1,) + (1,) * (log_values.ndim - 1))


def compose_log_z(log_z: Tensor, log_weights: Tensor, *, checked: bool = False) -> Tensor:
    """Composite ``log Z = logsumexp_f(log w_f + log Z^f)``: ``(F, *S) -> (*S)``.

    Exact for the composite final cost (the Bellman equation is linear in ``Z``).
    """
    return torch.logsumexp(_check_log_weights(log_z, log_weights, checked) + log_z, dim=0)


def compose_final_cost(final_costs: Tensor, log_weights: Tensor, lam: float = 1.0, *, checked: bool = False) -> Tensor:
    """Composite final cost ``h = -λ log Σ_f w_f exp(-h^f/λ)``: ``(F, *S) -> (*S)``; ``λ`` finite
    and positive, else a ``ValueError`` (with ``checked``, the caller checked it with the weights)."""
    if not checked:
        lam = check_positive_float("lam", lam)
    return -lam * torch.logsumexp(_check_log_weights(final_costs, log_weights, checked) - final_costs / lam, dim=0)


def one_hot_log_weights(n_tasks: int, task: int, like: Tensor) -> Tensor:
    """``(F,)`` log-weights that keep task ``task`` alone (0 there, ``-inf`` elsewhere), in ``like``'s
    dtype and device: composing with them gives that component back."""
    out = torch.full((n_tasks,), -torch.inf, dtype=like.dtype, device=like.device)
    out[task] = 0.0
    return out


def mixing_weights(log_values: Tensor, log_weights: Tensor, *, checked: bool = False) -> Tensor:
    """Per-state mixing weights ``W_f = softmax_f(log w_f + log_values^f)``: ``(F, *B) -> (F, *B)``.

    ``log_values`` is ``log G[Z^f]`` in discrete time (Theorem 1) and ``log Z^f(x, t)`` in
    continuous time (Theorem 2). NaN at a state where every ``log w_f + log_values^f`` is ``-inf``:
    no component reaches an exit there, and the mix is undefined (the composite ``log Z`` is ``-inf``).
    """
    return torch.softmax(_check_log_weights(log_values, log_weights, checked) + log_values, dim=0)


def log_mixing_weights(log_values: Tensor, log_weights: Tensor, *, checked: bool = False) -> Tensor:
    """``log W_f = log_softmax_f(log w_f + log_values^f)``: ``(F, *B) -> (F, *B)``; keeps weights
    that :func:`mixing_weights` would underflow to 0."""
    return torch.log_softmax(_check_log_weights(log_values, log_weights, checked) + log_values, dim=0)


def compose_controls(controls: Tensor, log_values: Tensor, log_weights: Tensor, *, checked: bool = False) -> Tensor:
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
    weights = mixing_weights(log_values, log_weights, checked=checked)
    return (weights.unsqueeze(-1) * controls).sum(0)
