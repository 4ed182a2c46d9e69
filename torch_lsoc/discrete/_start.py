"""Warm starts of :func:`~torch_lsoc.discrete.solve`: a given ``log_z0``, checked, and the states that can exit.

From ``-inf`` the iteration itself finds the states with no reachable finite exit (they stay
``-inf``). From a finite start it cannot: on a closed set of states with ``q = 0`` every constant
is a fixed point. So a warm start first computes the reachable set exactly, on bool masks: a
state can exit iff it is a boundary state with finite ``h`` or an interior state with a
successor that can. Nothing but the support of ``p̄`` is read, mode by mode; and where every
factor's support is primitive and every exit finite, not even that (every state can exit).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._validate import check_like, refuse_tracked
from ._fixed_point import raise_if_stuck
from ._problem import FirstExitProblem, format_state
from ._support import leading_to, primitive


def reachable(problem: FirstExitProblem) -> Tensor:
    """``(F, S_1..S_k)`` bool: the states from which a finite-cost exit is reachable.

    Where every boundary state is a finite exit of every task and every factor is
    :func:`~._support.primitive`, that is every state, with no search (on the paper's subsystem
    the search was an eighth of a whole solve: one joint pass per step of the longest shortest path).
    """
    shape, passive, n_tasks = problem.state_shape, problem.passive, problem.n_tasks
    if every_state_can_exit(problem):
        return torch.ones((1,) * (len(shape) + 1), dtype=torch.bool, device=problem.q.device).expand(n_tasks, *shape)
    exits = (problem.boundary & torch.isfinite(problem.log_z_boundary)).reshape(n_tasks, -1)
    if n_tasks == 1 or bool((exits == exits[:1]).all()):  # the usual case: one pattern for every task
        patterns, which = exits[:1], None
    else:  # tasks share most patterns
        patterns, which = torch.unique(exits, dim=0, return_inverse=True)
    mask = leading_to(patterns.reshape((-1, *shape)), problem.interior, passive)
    return mask.expand(n_tasks, *shape) if which is None else mask[which]


def every_state_can_exit(problem: FirstExitProblem) -> bool:
    """Every exit of every task is finite and every factor is :func:`~._support.primitive`: then every state can exit."""
    return bool(torch.isfinite(problem.boundary_log_z).all()) and all(primitive(f) for f in problem.passive.factors)


def warm_start(problem: FirstExitProblem, init: Tensor | str, allow_unreachable: bool) -> tuple[Tensor, bool]:
    """The first iterate from a user's ``init (F, S_1..S_k)`` or ``(S_1..S_k)``: ``-h/λ`` on the
    boundary, ``init`` on the interior states that can exit, ``-inf`` on those that cannot; and
    whether a finite state may turn ``-inf`` in a later iterate (see :func:`~._fixed_point.may_fall`):
    not where ``init`` is finite on every state that can exit, since each of those has a successor
    that can.

    ``init="above"``: every task's largest ``-h/λ`` on its boundary, a super-solution
    (``T(c) = c - q/λ <= c`` on the interior), so the iterates fall monotonically. A tensor
    ``init`` is lowered to that bound wherever it lies above it (the solution does not: ``q >= 0``).
    """
    shape = problem.state_shape
    # Every task's largest -h/λ bounds its solution from above: "above" starts there.
    above = problem.largest_boundary_log_z.reshape((-1,) + (1,) * len(shape))
    if isinstance(init, str):
        if init != "above":
            raise ValueError(f"init must be a tensor, 'above', 'auto' or None, got {init!r}")
        init, finite_init = above, True
    else:
        check_init(problem, init)
        # Lowered to that bound where above it: the iterates would fall there anyway, but a start far
        # above hides its error in the change relative to 1 + |log_z| (measured: one entry at 1e12
        # "converged" in 5 sweeps, 1e12 off), and Newton from above it can diverge (a random start
        # above the bound of 2 of 4 tasks: 3e15 off, "converged").
        init, finite_init = torch.minimum(init, above), False
    # None where every state can exit: nothing to check, and no state to set to -inf.
    can_exit = None if every_state_can_exit(problem) else reachable(problem)
    if can_exit is not None and not allow_unreachable:
        raise_if_stuck(problem, problem.interior & ~can_exit)
    interior_start = init if can_exit is None else torch.where(can_exit, init, -math.inf)
    start = torch.where(problem.boundary, problem.log_z_boundary, interior_start)
    exiting = problem.interior if can_exit is None else can_exit & problem.interior
    gaps = not finite_init and bool((exiting & torch.isneginf(init)).any())
    return start.contiguous(), gaps


def check_init(problem: FirstExitProblem, init) -> None:
    """A user's ``init``: a tensor of the problem's dtype and device, ``(F, S..)``, ``(1, S..)`` or
    ``(S..)``, finite or ``-inf``."""
    shape = problem.state_shape
    if not isinstance(init, Tensor):
        raise TypeError(f"init must be a torch.Tensor, got {type(init).__name__}")
    check_like(init, "init", problem.q.dtype, problem.q.device)
    refuse_tracked("init", init)  # as for P, q and h: the sweeps' out= writes would refuse it deep inside, naming nothing
    full = init.unsqueeze(0) if tuple(init.shape) == shape else init
    if tuple(full.shape[1:]) != shape or full.shape[0] not in (1, problem.n_tasks):
        raise ValueError(f"init must be ({problem.n_tasks}, *{shape}) or {shape}, got {tuple(init.shape)}")
    bad = torch.isnan(full) | (full == math.inf)
    if bool(bad.any()):
        flat = bad.flatten(1).any(0).nonzero()[0].item()
        raise ValueError(f"init must be finite or -inf: it is NaN or +inf at state {format_state(flat, shape)}")
