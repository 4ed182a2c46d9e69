"""Validated first-exit problems: passive dynamics, state cost, boundary and F final costs."""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import check_dtype, check_like, refuse_tracked
from ._passive import KroneckerPassive, as_passive


def format_state(flat_index: int, state_shape: tuple[int, ...]) -> str:
    """A flat joint-state index as a readable multi-index, e.g. ``(3, 0, 24)``."""
    idx = []
    for size in reversed(state_shape):
        idx.append(flat_index % size)
        flat_index //= size
    return str(tuple(reversed(idx))) if len(state_shape) > 1 else str(idx[0])


def check_state_tensor(t, name: str, state_shape: tuple[int, ...]) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if tuple(t.shape) != state_shape:
        raise ValueError(f"{name} must have the state shape {state_shape}, got {tuple(t.shape)}")
    return t


@dataclass(frozen=True)
class FirstExitProblem:
    """A batch of ``F`` first-exit LMDPs sharing passive dynamics, state cost and boundary.

    Attributes:
        passive: the joint passive operator, state shape ``(S_1..S_k)``.
        q: ``(S_1..S_k)`` state cost, finite and ``>= 0``.
        boundary: ``(S_1..S_k)`` bool mask of absorbing states.
        log_z_boundary: ``(F, S_1..S_k)`` ``-h/λ`` on the boundary, ``-inf`` elsewhere.
        lam: temperature ``λ > 0``.
    """

    passive: KroneckerPassive
    q: Tensor
    boundary: Tensor
    log_z_boundary: Tensor
    lam: float

    @property
    def state_shape(self) -> tuple[int, ...]:
        return self.passive.state_shape

    @property
    def n_tasks(self) -> int:
        return self.log_z_boundary.shape[0]

    @functools.cached_property
    def interior(self) -> Tensor:
        return ~self.boundary

    @functools.cached_property
    def neg_q_over_lam(self) -> Tensor:
        """``-q/λ``, computed once (every sweep adds it)."""
        return -self.q / self.lam

    @functools.cached_property
    def boundary_index(self) -> Tensor:
        """``(n_B,)`` flat indices of the boundary states."""
        return self.boundary.reshape(-1).nonzero().squeeze(1)

    @functools.cached_property
    def largest_boundary_log_z(self) -> Tensor:
        """``(F,)`` every task's largest ``-h/λ``: an upper bound of its solution (``q >= 0``);
        finite, as :func:`make_problem` refuses a task that forbids every exit."""
        return self.boundary_log_z.amax(1)

    @functools.cached_property
    def least_interior_q(self) -> float:
        """The smallest ``q`` on the interior (``inf`` where there is none)."""
        return float(self.q.masked_fill(self.boundary, math.inf).amin())

    @functools.cached_property
    def boundary_log_z(self) -> Tensor:
        """``(F, n_B)`` ``-h/λ`` on the boundary states, in ``boundary_index`` order."""
        return self.log_z_boundary.reshape(self.n_tasks, -1).index_select(1, self.boundary_index)


def check_lam(lam) -> float:
    """``lam`` as a float: a real number (or one-element tensor), finite and positive."""
    if isinstance(lam, Tensor):
        if lam.numel() != 1:
            raise ValueError(f"lam must be one number, got a tensor of shape {tuple(lam.shape)}")
        lam = lam.item()
    if isinstance(lam, bool) or not isinstance(lam, numbers.Real):  # "1" is no temperature: float() would take it
        raise ValueError(f"lam must be a finite positive number, got {lam!r}")
    lam = float(lam)
    if not math.isfinite(lam) or lam <= 0:
        raise ValueError(f"lam must be finite and positive, got {lam}")
    return lam


def make_problem(P, q: Tensor, boundary: Tensor, h: Tensor, lam: float = 1.0) -> FirstExitProblem:
    """Validate the inputs of :func:`solve` once and normalise their shapes.

    ``h`` is ``(F, *state_shape)`` or ``state_shape`` (F = 1); only its boundary entries are read;
    ``+inf`` marks a forbidden exit.
    """
    passive = as_passive(P)
    shape, dtype, device = passive.state_shape, passive.dtype, passive.device
    lam = check_lam(lam)
    q = check_state_tensor(q, "q", shape)
    check_like(q, "q", dtype, device)
    # The sweeps write into reused buffers (out=), which autograd, reverse or forward mode
    # (torch.func's transforms included), refuses deep inside with a message that names none of these inputs.
    # h and q first: inside a torch.func transform of either, the factors built from P are wrapped too.
    refuse_tracked("h", h if isinstance(h, Tensor) else None)
    refuse_tracked("q", q)
    refuse_tracked("P", *(f.log_p for f in passive.factors))
    least, most = torch.aminmax(q)  # one pass for the usual case; NaN propagates into both
    if not (bool(least >= 0) and bool(most < math.inf)):
        if not bool(torch.isfinite(q).all()):
            bad = (~torch.isfinite(q)).reshape(-1).nonzero()[0].item()
            raise ValueError(f"q must be finite: q{format_state(bad, shape)} = {q.reshape(-1)[bad].item()}")
        bad = (q < 0).reshape(-1).nonzero()[0].item()
        raise ValueError(f"q must be >= 0: q{format_state(bad, shape)} = {q.reshape(-1)[bad].item():.6g}")
    boundary = check_state_tensor(boundary, "boundary", shape)
    if boundary.dtype != torch.bool:
        raise TypeError(f"boundary must be a bool mask, got {boundary.dtype}")
    if boundary.device != device:
        raise TypeError(f"boundary is on {boundary.device}, but P is on {device}")
    if not bool(boundary.any()):
        raise ValueError("the boundary is empty: a first-exit problem needs at least one absorbing state")
    if not isinstance(h, Tensor):
        raise TypeError(f"h must be a torch.Tensor, got {type(h).__name__}")
    check_dtype("h", h)
    check_like(h, "h", dtype, device)
    if tuple(h.shape) == shape:
        h = h.unsqueeze(0)
    if h.ndim != len(shape) + 1 or tuple(h.shape[1:]) != shape:
        raise ValueError(f"h must be (F, *{shape}) or {shape}, got {tuple(h.shape)}")
    if h.shape[0] == 0:
        raise ValueError("h has F = 0 tasks: give at least one final cost")
    boundary_index = boundary.reshape(-1).nonzero().squeeze(1)
    h_b = h.reshape(h.shape[0], -1).index_select(1, boundary_index)
    if bool(torch.isnan(h_b).any()):
        raise ValueError("h is NaN on a boundary state")
    if bool((h_b == -math.inf).any()):
        raise ValueError("h is -inf on a boundary state: a final cost must be finite or +inf (forbidden exit)")
    all_forbidden = torch.isinf(h_b).all(1).nonzero()
    if len(all_forbidden):
        raise ValueError(f"task {all_forbidden[0].item()} forbids every exit (h = +inf on the whole boundary)")
    # h / -λ is -h/λ to the bit, and +inf off the boundary becomes -inf: one pass fewer.
    log_z_b = torch.where(boundary, h, math.inf).div_(-lam)
    problem = FirstExitProblem(passive, q, boundary, log_z_b, lam)
    problem.__dict__["boundary_index"] = boundary_index  # the cached property, already computed
    return problem
