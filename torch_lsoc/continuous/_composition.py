"""Theorem 2 on estimates: the composite of ``F`` components' ``log Z^f`` and ``u^f``.

Uses :mod:`torch_lsoc._compose` (``compose_log_z``, ``compose_controls``, ``log_mixing_weights``).
From shared rollouts the composite equals, to round-off, the path-integral estimate of the
composed final cost ``h = −λ log Σ_f w̃_f exp(−h^f/λ)``: its sample weights are
``Σ_f W_f w^f_k`` with ``W_f = softmax_f(log w̃_f + log Ẑ^f)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._compose import check_log_weights, compose_controls, compose_log_z, log_mixing_weights
from .._validate import as_float, check_shape
from ._estimate import DesirabilityEstimate, effective_sample_size


def compose_estimate(estimate: DesirabilityEstimate, log_weights: Tensor) -> DesirabilityEstimate:
    """The composite task of ``F`` components as a one-task estimate.

    Args:
        estimate: ``F`` components at the same ``*B`` states and time.
        log_weights: ``(F,)`` log task weights ``log w̃`` (e.g. ``kernel_log_weights``), each finite
            or ``-inf``, not all ``-inf``.
    Returns:
        ``log_z (1, *B)``, ``control (1, *B, nu)``; plan, sample weights and ESS when the components have them.
        Where the composite's ``log Z`` is ``-inf`` (every weighted component unreachable) it
        follows the components' convention (see
        :func:`~torch_lsoc.continuous._path_integral.path_integral_estimate`): the components are
        mixed by ``w̃`` alone, so sampled components' uniform weights give the rollouts' mean
        control, and the ESS is 0.
    """
    log_z = estimate.log_z
    return compose_estimate_trusted(estimate, check_log_weights(log_weights, estimate.n_tasks, log_z.dtype, log_z.device))


def compose_estimate_trusted(estimate: DesirabilityEstimate, log_weights: Tensor) -> DesirabilityEstimate:
    """:func:`compose_estimate` with ``log_weights`` already checked by :func:`check_log_weights`
    (a controller checks them once, not at every step)."""
    log_z = estimate.log_z
    log_weights = as_float("log_weights", log_weights, log_z.dtype, log_z.device)
    check_shape("log_weights", log_weights, (estimate.n_tasks,), " (one per component task)")
    composite_log_z = compose_log_z(log_z, log_weights, checked=True)
    unreachable = torch.isneginf(composite_log_z)
    # There every log w̃_f + log Ẑ^f is -inf and their softmax NaN: mix by w̃ alone instead.
    log_values = torch.where(unreachable, 0.0, log_z)
    control = compose_controls(estimate.control, log_values, log_weights, checked=True).unsqueeze(0)
    sequence = ess = log_sample_weights = None
    if estimate.control_sequence is not None:
        steps = estimate.control_sequence.shape[1]
        sequence = compose_controls(
            estimate.control_sequence, log_values.unsqueeze(1).expand(log_z.shape[0], steps, *log_z.shape[1:]), log_weights,
            checked=True,
        ).unsqueeze(0)
    if estimate.log_sample_weights is not None:
        log_mix = log_mixing_weights(log_values, log_weights, checked=True).unsqueeze(-1)
        log_sample_weights = torch.logsumexp(log_mix + estimate.log_sample_weights, dim=0, keepdim=True)
        ess = torch.where(unreachable, 0.0, effective_sample_size(log_sample_weights))
    return DesirabilityEstimate(
        log_z=composite_log_z.unsqueeze(0),
        control=control,
        ess=ess,
        control_sequence=sequence,
        log_sample_weights=log_sample_weights,
    )
