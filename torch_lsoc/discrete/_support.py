"""The support of ``p̄`` on bool masks: which joint states have a successor in a given set.

Exact (no arithmetic on probabilities, so nothing underflows), mode by mode like every joint
operation: ``any_{ȳ ∈ succ(x̄)} mask(ȳ)`` is an ``any`` over one member's successors at a time.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._passive import KroneckerPassive, PassiveFactor
from ._stencil import GridStencil, shifted


def any_successor(mask: Tensor, factor: PassiveFactor, dim: int) -> Tensor:
    """``out[.., x, ..] = any_{x' ∈ succ(x)} mask[.., x', ..]`` along ``dim`` of a bool mask."""
    shape, n = mask.shape, factor.n_states
    m = mask.reshape(math.prod(shape[:dim]), n, -1)
    if isinstance(factor, GridStencil):
        allowed = factor.weights > 0
        out = m & allowed[0]
        for d, offset in factor.moves:
            dst, src = shifted(offset, n)
            out[:, dst] |= m[:, src] & allowed[d, dst]
        return out.view(shape)
    valid = torch.isfinite(factor.log_p).unsqueeze(-1)  # (S, D, 1)
    gathered = m.index_select(1, factor.successors.reshape(-1)).view(m.shape[0], n, factor.max_successors, -1)
    return (gathered & valid).any(2).view(shape)


def successor_in(mask: Tensor, passive: KroneckerPassive) -> Tensor:
    """``(*B, S_1..S_k)`` bool: states with a joint successor in ``mask (*B, S_1..S_k)``."""
    lead = mask.ndim - len(passive.factors)
    for a, factor in enumerate(passive.factors):
        mask = any_successor(mask, factor, lead + a)
    return mask
