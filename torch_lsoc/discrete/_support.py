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

# Factors up to this many states, on masks up to this many elements, are applied as one float32
# matmul with their 0/1 support (successor counts, exact in float32 up to 2^24): on the paper's
# subsystem (3 × 25 cells) the stencil's 5 shifted ANDs and ORs per mode made the warm start's
# reachable set a quarter of the whole solve. On large masks the bool ops read a quarter of the bytes.
SUPPORT_DENSE_MAX_STATES = 128
SUPPORT_DENSE_MAX_ELEMENTS = 1 << 20


def support_matrix(factor: PassiveFactor) -> Tensor:
    """``(S, S)`` float32 0/1: ``x' ∈ succ(x)`` at ``[x, x']``, from the successor lists (not from
    ``dense()``, whose probabilities could underflow to 0); built once per factor."""
    cached = factor.__dict__.get("_support")
    if cached is None:
        cached = torch.zeros(factor.n_states, factor.n_states, dtype=torch.float32, device=factor.successors.device)
        cached.scatter_add_(1, factor.successors, torch.isfinite(factor.log_p).to(torch.float32))
        cached = factor._support = (cached > 0).to(torch.float32)
    return cached


def any_successor(mask: Tensor, factor: PassiveFactor, dim: int) -> Tensor:
    """``out[.., x, ..] = any_{x' ∈ succ(x)} mask[.., x', ..]`` along ``dim`` of a bool mask."""
    shape, n = mask.shape, factor.n_states
    m = mask.reshape(math.prod(shape[:dim]), n, -1)
    if n <= SUPPORT_DENSE_MAX_STATES and mask.numel() <= SUPPORT_DENSE_MAX_ELEMENTS:
        # One GEMM with this mode leading (a batched product of many small matrices costs more
        # here than the two small copies).
        pre, post = m.shape[0], m.shape[2]
        lead = torch.empty((n, pre, post), dtype=torch.float32, device=m.device).copy_(m.transpose(0, 1))
        counts = (support_matrix(factor) @ lead.view(n, -1)).view(n, pre, post).transpose(0, 1)
        return (counts > 0).reshape(shape)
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


def _dense_successor_in(mask: Tensor, passive: KroneckerPassive) -> Tensor:
    """:func:`successor_in` as one GEMM per mode with no copies between them: each GEMM contracts
    the trailing axis and writes it in front (``(M, S) → (S', M)``), so after ``k`` of them the
    layout is ``(S_1'..S_k', *B)`` and the lead axes go back to the front as a view.

    Successor counts are summed across modes without thresholding in between: they stay at most
    the mask's element count (≤ 2^20), integers exact in float32, and a sum of non-negative
    terms is positive exactly when one of them is.
    """
    shape = mask.shape
    counts = mask.to(torch.float32).reshape(-1)
    for factor in reversed(passive.factors):
        n = factor.n_states
        counts = (support_matrix(factor) @ counts.view(-1, n).T).reshape(-1)
    lead = mask.ndim - len(passive.factors)
    rotated = (counts > 0).view(passive.state_shape + shape[:lead])
    return rotated.permute(*range(len(passive.factors), mask.ndim), *range(len(passive.factors)))


def successor_in(mask: Tensor, passive: KroneckerPassive) -> Tensor:
    """``(*B, S_1..S_k)`` bool: states with a joint successor in ``mask (*B, S_1..S_k)``."""
    small = all(f.n_states <= SUPPORT_DENSE_MAX_STATES for f in passive.factors)
    if small and mask.numel() <= SUPPORT_DENSE_MAX_ELEMENTS:
        return _dense_successor_in(mask, passive)
    lead = mask.ndim - len(passive.factors)
    for a, factor in enumerate(passive.factors):
        mask = any_successor(mask, factor, lead + a)
    return mask


def leading_to(targets: Tensor, interior: Tensor, passive: KroneckerPassive, through: Tensor | None = None) -> Tensor:
    """``targets (*B, S_1..S_k)`` and the ``interior`` states from which a path of passive moves
    (entering only states of ``through``, where given) reaches one of them: a backward search, one
    :func:`successor_in` per step of the longest such path."""
    reached = targets
    while True:
        grown = reached | (interior & successor_in(reached if through is None else reached & through, passive))
        if torch.equal(grown, reached):
            return reached
        reached = grown


def primitive(factor: PassiveFactor) -> bool:
    """Whether some power of the factor's support is positive everywhere: its graph is strongly
    connected and has a self-loop (which makes a connected chain aperiodic; a chain that is
    aperiodic without one reads ``False`` here, which only costs the search it saves). Checked on the
    successor lists once per factor.

    A product of primitive chains is primitive, so with every factor primitive each joint state
    reaches every other one, the boundary included.
    """
    cached = factor.__dict__.get("_primitive")
    if cached is None:
        valid = torch.isfinite(factor.log_p)
        own = torch.arange(factor.n_states, device=valid.device).unsqueeze(1)
        cached = bool((valid & (factor.successors == own)).any()) and _strongly_connected(factor.successors, valid)
        factor._primitive = cached
    return cached


def _strongly_connected(successors: Tensor, valid: Tensor) -> bool:
    """Every state reaches state 0 and is reached from it, on padded successor lists ``(S, D)``."""
    n = successors.shape[0]
    targets = successors[valid]  # the edges x → successors[x], as (sources, targets)
    sources = torch.arange(n, device=successors.device).unsqueeze(1).expand_as(successors)[valid]
    for start, end in ((sources, targets), (targets, sources)):  # forward from 0, then backward to it
        seen = torch.zeros(n, dtype=torch.bool, device=successors.device)
        seen[0] = True
        while True:
            grown = seen.clone()
            grown[end[seen[start]]] = True
            if torch.equal(grown, seen):
                break
            seen = grown
        if not bool(seen.all()):
            return False
    return True
