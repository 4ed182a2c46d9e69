"""State running costs ``q(x, t)``: ``(*B, nx) -> (*B,)``, shared by every task being composed.

The paper's running costs (§IV-B) are sums of distance terms on member positions, each shifted
by an offset (the initial distance ``d_max``): see :class:`GoalDistanceCost` and
:class:`PairDistanceCost`. :class:`QuadraticCost` serves the linear-quadratic oracle.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._validate import TensorHolder, as_float, as_vector, check_finite, check_shape


def member_positions(x: Tensor, n_members: int, nx_member: int, position_dims: slice) -> Tensor:
    """Positions of the members of a stacked state: ``(*B, M*nx_a) -> (*B, M, len(position_dims))``."""
    return x.unflatten(-1, (n_members, nx_member))[..., position_dims]


def planar_norm(d: Tensor) -> Tensor:
    """``‖d‖`` over a trailing axis of 2: ``(..., 2) -> (...)``.

    As the root of a matmul with ones: on CPU a reduction over a short trailing axis is the slow
    kind (``vector_norm`` measured 2.5× slower on ``(20, 512, 1, 2)``). Under autograd it is
    ``vector_norm``, whose gradient at 0 is 0 (the root's is not).
    """
    if d.requires_grad:
        return torch.linalg.vector_norm(d, dim=-1)
    return ((d * d) @ d.new_ones(2)).sqrt_()


class _PositionCost(TensorHolder):
    time_invariant = True  # q(x, t) = q(x): rollouts may evaluate all steps in one call

    def __init__(self, n_members: int, nx_member: int, position_dims: tuple[int, int]):
        self.n_members, self.nx_member = int(n_members), int(nx_member)
        self.nx = self.n_members * self.nx_member
        lo, hi = position_dims
        if hi != lo + 1 or not 0 <= lo < hi < self.nx_member:
            raise ValueError(f"position_dims must be two adjacent state indices below {self.nx_member}, got {position_dims}")
        self.position_dims = slice(lo, hi + 1)

    def _columns(self, members: Tensor) -> Tensor:
        """Flat state columns of the positions of ``members (...)``: ``(..., 2)``."""
        start = self.position_dims.start
        return members.unsqueeze(-1) * self.nx_member + start + torch.arange(2, device=members.device)

    def _linear_map(self, plus: Tensor, minus: Tensor | None, like: Tensor) -> Tensor:
        """``(nx, 2G)``: ``x @ map`` stacks the ``G`` planar vectors ``p_plus − p_minus`` (or ``p_plus``).

        One matmul where an index_select and a subtraction cost two passes each over all rollout
        states (its entries are 0 and ±1, so every vector is exactly the difference it names). An
        infinite coordinate anywhere in a state makes its cost NaN (0 · inf), which the estimators
        name as an error.
        """
        out = like.new_zeros(self.nx, plus.numel() * 2)
        rows = torch.arange(out.shape[1], device=like.device)
        out[self._columns(plus).reshape(-1), rows] = 1.0
        if minus is not None:
            out[self._columns(minus).reshape(-1), rows] = -1.0
        return out


def _term_vector(name: str, value, n: int, like: Tensor) -> Tensor:
    return as_vector(name, value, n, like, " (one per term)")


class GoalDistanceCost(_PositionCost):
    """``Σ_g weight_g · (‖p_{member_g} − goal_g‖ − offset_g)``: ``(*B, M*nx_a) -> (*B,)``.

    Args:
        n_members: members ``M`` of the stacked state.
        members: ``(G,)`` member positions (0-based, in subsystem order) of the ``G`` goal terms.
        goals: ``(G, 2)`` goal positions.
        weights, offsets: ``(G,)`` or scalars (the paper: weight 0.9, offset the initial distance).
        nx_member: state size of one member (4 for the unicycle); position_dims: its position indices.
    """

    def __init__(self, n_members, members, goals, weights, offsets=0.0, *, nx_member=4, position_dims=(0, 1), dtype=None, device=None):
        super().__init__(n_members, nx_member, position_dims)
        self.goals = as_float("goals", goals, dtype, device)
        check_shape("goals", self.goals, (None, 2))
        check_finite("goals", self.goals)
        n = self.goals.shape[0]
        self.members = torch.as_tensor(members, dtype=torch.long, device=self.goals.device).reshape(-1)
        check_shape("members", self.members, (n,), " (one member per goal)")
        if bool(((self.members < 0) | (self.members >= self.n_members)).any()):
            raise ValueError(f"members must be in 0..{self.n_members - 1}, got {self.members.tolist()}")
        self.weights = _term_vector("weights", weights, n, self.goals)
        self.offsets = _term_vector("offsets", offsets, n, self.goals)
        self.positions = self._linear_map(self.members, None, self.goals)
        self.flat_goals = self.goals.reshape(-1)
        self.constant = (self.weights * self.offsets).sum()

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        offsets = (x @ self.positions - self.flat_goals).unflatten(-1, self.goals.shape)
        return planar_norm(offsets) @ self.weights - self.constant


class PairDistanceCost(_PositionCost):
    """``Σ_p weight_p · (‖p_i − p_j‖ − offset_p)`` over member pairs ``(i, j)``: ``(*B, M*nx_a) -> (*B,)``.

    Args:
        pairs: ``(P, 2)`` member positions (0-based, in subsystem order).
        weights, offsets: ``(P,)`` or scalars (the paper: weight 1.5, offset the initial distance).
    """

    def __init__(self, n_members, pairs, weights, offsets=0.0, *, nx_member=4, position_dims=(0, 1), dtype=None, device=None):
        super().__init__(n_members, nx_member, position_dims)
        self.pairs = torch.as_tensor(pairs, dtype=torch.long).reshape(-1, 2)
        if bool(((self.pairs < 0) | (self.pairs >= self.n_members)).any()) or bool((self.pairs[:, 0] == self.pairs[:, 1]).any()):
            raise ValueError(f"pairs must join two different members in 0..{self.n_members - 1}, got {self.pairs.tolist()}")
        like = as_float("weights", weights, dtype, device)
        self.pairs = self.pairs.to(like.device)
        self.weights = _term_vector("weights", like, self.pairs.shape[0], like)
        self.offsets = _term_vector("offsets", offsets, self.pairs.shape[0], like)
        self.differences = self._linear_map(self.pairs[:, 0], self.pairs[:, 1], like)
        self.constant = (self.weights * self.offsets).sum()

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        return planar_norm((x @ self.differences).unflatten(-1, (-1, 2))) @ self.weights - self.constant


class QuadraticCost(TensorHolder):
    """``½ (x − target)ᵀ Q (x − target)``: ``(*B, nx) -> (*B,)``.

    Args:
        Q: ``(nx, nx)`` symmetric positive semi-definite.
        target: ``(nx,)``; zero by default.
    """

    time_invariant = True

    def __init__(self, Q, target=None, *, dtype=None, device=None):
        self.Q = as_float("Q", Q, dtype, device)
        if self.Q.ndim != 2 or self.Q.shape[0] != self.Q.shape[1]:
            raise ValueError(f"Q must be square (nx, nx), got shape {tuple(self.Q.shape)}")
        check_finite("Q", self.Q)
        self.nx = self.Q.shape[0]
        self.target = torch.zeros_like(self.Q[0]) if target is None else as_float("target", target, self.Q.dtype, self.Q.device)
        check_shape("target", self.target, (self.nx,))

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        d = x - self.target
        # A matmul with ones, not .sum(-1): on CPU a reduction over a short trailing axis is the
        # slow kind (measured 4.7× slower on (15, 500, 2) states).
        return 0.5 * (((d @ self.Q) * d) @ d.new_ones(self.nx))


class SumCost(TensorHolder):
    """The sum of running costs ``Σ_i q_i(x, t)``: ``(*B, nx) -> (*B,)``."""

    def __init__(self, *costs):
        if not costs:
            raise ValueError("SumCost needs at least one cost")
        self.costs = list(costs)

    @property
    def time_invariant(self) -> bool:
        return all(getattr(c, "time_invariant", False) for c in self.costs)

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        total = self.costs[0](x, t)
        for cost in self.costs[1:]:
            total = total + cost(x, t)
        return total
