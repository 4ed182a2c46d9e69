"""Warm starts of :func:`.solve`: a given ``log_z0``, checked, and the states that can exit.

From ``-inf`` the iteration itself finds the states with no reachable finite exit (they stay
``-inf``). From a finite start it cannot: on a closed set of states with ``q = 0`` every constant
is a fixed point. So a warm start first computes the reachable set exactly, on bool masks: a
state can exit iff it is a boundary state with finite ``h`` or an interior state with a
successor that can. Nothing but the support of ``p̄`` is read, mode by mode.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .fixed_point import raise_if_unreachable
from .passive import KroneckerPassive, PassiveFactor
from .problem import FirstExitProblem, check_like, format_state
from .stencil import GridStencil, _shifted


def _any_successor(mask: Tensor, factor: PassiveFactor, dim: int) -> Tensor:
    """``out[.., x, ..] = any_{x' ∈ succ(x)} mask[.., x', ..]`` along ``dim`` of a bool mask."""
    shape, n = mask.shape, factor.n_states
    m = mask.reshape(math.prod(shape[:dim]), n, -1)
    if isinstance(factor, GridStencil):
        allowed = factor.weights > 0
        out = m & allowed[0]
        for d, offset in factor.moves:
            dst, src = _shifted(offset, n)
            out[:, dst] |= m[:, src] & allowed[d, dst]
        return out.view(shape)
    valid = torch.isfinite(factor.log_p).unsqueeze(-1)  # (S, D, 1)
    gathered = m.index_select(1, factor.successors.reshape(-1)).view(m.shape[0], n, factor.max_successors, -1)
    return (gathered & valid).any(2).view(shape)


def reachable(problem: FirstExitProblem) -> Tensor:
    """``(F, S_1..S_k)`` bool: the states from which a finite-cost exit is reachable."""
    shape, passive = problem.state_shape, problem.passive
    exits = (problem.boundary & torch.isfinite(problem.log_z_boundary)).reshape(problem.n_tasks, -1)
    patterns, which = torch.unique(exits, dim=0, return_inverse=True)  # tasks share most patterns
    mask = patterns.reshape((-1, *shape))
    interior = problem.interior
    while True:
        grown = mask | (interior & _successor_in(mask, passive))
        if torch.equal(grown, mask):
            return mask[which]
        mask = grown


def _successor_in(mask: Tensor, passive: KroneckerPassive) -> Tensor:
    lead = mask.ndim - len(passive.factors)
    for a, factor in enumerate(passive.factors):
        mask = _any_successor(mask, factor, lead + a)
    return mask


def warm_start(problem: FirstExitProblem, init: Tensor, allow_unreachable: bool) -> Tensor:
    """The first iterate from a user's ``init (F, S_1..S_k)`` or ``(S_1..S_k)``: ``-h/λ`` on the
    boundary, ``init`` on the interior states that can exit, ``-inf`` on those that cannot."""
    shape = problem.state_shape
    if not isinstance(init, Tensor):
        raise TypeError(f"init must be a torch.Tensor, got {type(init).__name__}")
    check_like(init, "init", problem.q.dtype, problem.q.device)
    if tuple(init.shape) == shape:
        init = init.unsqueeze(0)
    if tuple(init.shape[1:]) != shape or init.shape[0] not in (1, problem.n_tasks):
        raise ValueError(f"init must be ({problem.n_tasks}, *{shape}) or {shape}, got {tuple(init.shape)}")
    bad = torch.isnan(init) | (init == math.inf)
    if bool(bad.any()):
        flat = bad.flatten(1).any(0).nonzero()[0].item()
        raise ValueError(f"init must be finite or -inf: it is NaN or +inf at state {format_state(flat, shape)}")
    can_exit = reachable(problem)
    start = torch.where(can_exit, init, -math.inf)
    if not allow_unreachable:
        raise_if_unreachable(problem, start.expand(problem.log_z_boundary.shape))
    return torch.where(problem.boundary, problem.log_z_boundary, start).contiguous()
