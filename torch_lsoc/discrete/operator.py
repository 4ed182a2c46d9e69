"""Applying the joint passive operator in log space: ``log G[Z](x̄) = log Σ_x̄' p̄(x̄'|x̄) Z(x̄')``."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .passive import KroneckerPassive, PassiveFactor

# Elements in one gathered (successors × slice) buffer: bounds the temporary memory of a mode
# product to about 8 bytes × this in float64, whatever the joint state size.
CHUNK_ELEMENTS = 1 << 23


def log_apply_factor(log_v: Tensor, factor: PassiveFactor, dim: int) -> Tensor:
    """``logsumexp_{x'} (log p(x'|x) + log_v[..., x', ...])`` along ``dim``; same shape out."""
    shape = log_v.shape
    n, d = factor.n_states, factor.max_successors
    pre, post = math.prod(shape[:dim]), math.prod(shape[dim + 1 :])
    v = log_v.reshape(pre, n, post)
    index = factor.successors.reshape(-1)
    log_p = factor.log_p.reshape(1, n, d, 1)
    out = torch.empty_like(v)
    pre_step = max(1, CHUNK_ELEMENTS // (n * d * post))
    post_step = post if pre_step > 1 or n * d * post <= CHUNK_ELEMENTS else max(1, CHUNK_ELEMENTS // (n * d))
    for i in range(0, pre, pre_step):
        for j in range(0, post, post_step):
            block = v[i : i + pre_step, :, j : j + post_step]
            gathered = block.index_select(1, index).view(block.shape[0], n, d, block.shape[2])
            out[i : i + pre_step, :, j : j + post_step] = torch.logsumexp(gathered + log_p, dim=2)
    return out.view(shape)


def log_passive_apply(log_v: Tensor, passive: KroneckerPassive) -> Tensor:
    """``log G[exp(log_v)]`` over the trailing ``k`` state dims of ``log_v (*B, S_1..S_k)``.

    One gathered logsumexp per member agent (mode product); memory stays O(size of log_v).
    """
    k = len(passive.factors)
    lead = log_v.ndim - k
    for a, factor in enumerate(passive.factors):
        log_v = log_apply_factor(log_v, factor, lead + a)
    return log_v
