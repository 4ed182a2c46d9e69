"""State running costs ``q(x, t)``: ``(*B, nx) -> (*B,)``, shared by every task being composed.

The paper's running costs (§IV-B) are sums of distance terms on member positions, each shifted
by an offset (the initial distance ``d_max``): see :class:`GoalDistanceCost` and
:class:`PairDistanceCost`. :class:`QuadraticCost` serves the linear-quadratic oracle.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._validate import TensorHolder, as_float, as_vector, check_finite, check_shape, untracked


def check_running_cost(name: str, running_cost, probe: Tensor) -> None:
    """``q`` maps ``(*B, nx) -> (*B,)``, evaluated once on the two ``probe (2, nx)`` states
    (``None``: no running cost): a ``(*B, 1)`` or summed output would broadcast against the
    rollouts' or losses' batch."""
    if running_cost is None:
        return
    q = running_cost(probe, 0.0)
    if not isinstance(q, Tensor) or q.shape != (2,):
        raise ValueError(f"{name} must map (*B, nx) to (*B,) = (2,) on a (2, {probe.shape[-1]}) probe, "
                         f"got {tuple(q.shape) if isinstance(q, Tensor) else type(q).__name__}")


def member_positions(x: Tensor, n_members: int, nx_member: int, position_dims: slice) -> Tensor:
    """Positions of the members of a stacked state: ``(*B, M*nx_a) -> (*B, M, len(position_dims))``."""
    return x.unflatten(-1, (n_members, nx_member))[..., position_dims]


def planar_norm(d: Tensor) -> Tensor:
    """``‖d‖`` over a trailing axis of 2: ``(..., 2) -> (...)``.

    As the root of a matmul with ones: on CPU a reduction over a short trailing axis is the slow
    kind (``vector_norm`` measured 2.5× slower on ``(20, 512, 1, 2)``). Under autograd, reverse or
    forward mode (``torch.func``'s transforms included), it is ``vector_norm``, whose derivative at
    0 is 0 (the root's is not: forward mode's tangent there was NaN).
    """
    if not untracked(d):
        return torch.linalg.vector_norm(d, dim=-1)
    return ((d * d) @ d.new_ones(2)).sqrt_()


def planar_distance(p: Tensor, q: Tensor) -> Tensor:
    """``‖p − q‖`` over a trailing axis of 2 (broadcast): ``(..., 2), (..., 2) -> (...)``.

    From the x and y columns apart, ``√(dx² + dy²)``: the differences of positions read from a
    stacked state (stride 4) over a trailing axis of 2 are the slow kind of CPU loop. The same
    numbers as :func:`planar_norm` of ``p − q`` (its matmul with ones adds the two squares); on
    the 8-task final cost of 512 states of 3 unicycles 143 against 173 µs. Under autograd (reverse
    or forward mode, ``torch.func``'s transforms included: they refuse its ``out=``) it is
    :func:`planar_norm`'s ``vector_norm``.
    """
    if p.shape[-1] != 2 or q.shape[-1] != 2:
        raise ValueError(f"planar_distance needs points (..., 2), got {tuple(p.shape)} and {tuple(q.shape)}")
    if not untracked(p, q):
        return planar_norm(p - q)
    # In place on the two differences (fresh tensors): two temporaries, not five.
    dx, dy = p[..., 0] - q[..., 0], p[..., 1] - q[..., 1]
    return torch.add(dx.mul_(dx), dy.mul_(dy), out=dx).sqrt_()


def position_slice(position_dims: tuple[int, int], nx_member: int) -> slice:
    """The slice of a member's planar position: ``position_dims`` must be two adjacent indices below ``nx_member``."""
    lo, hi = position_dims
    if hi != lo + 1 or not 0 <= lo < hi < nx_member:
        raise ValueError(f"position_dims must be two adjacent state indices below {nx_member}, got {position_dims}")
    return slice(lo, hi + 1)


class _PositionCost(TensorHolder):
    time_invariant = True  # q(x, t) = q(x): rollouts may evaluate all steps in one call

    def __init__(self, n_members: int, nx_member: int, position_dims: tuple[int, int]):
        self.n_members, self.nx_member = int(n_members), int(nx_member)
        self.nx = self.n_members * self.nx_member
        self.position_dims = position_slice(position_dims, self.nx_member)

    def _shifted(self, weighted: Tensor) -> Tensor:
        """``weighted − constant``, the weighted offsets' sum: no pass without offsets, the same numbers."""
        constant = self.constant
        return weighted if constant is None else weighted - constant

    @property
    def constant(self) -> Tensor | None:
        """``Σ weight·offset``, or ``None`` where every offset is 0 and untracked (:func:`has_shifts`)."""
        return self._constant.get(self.weights, self.offsets)

    def _positions(self, x: Tensor, members: Tensor | slice) -> Tensor:
        """``(*B, M*nx_a) -> (*B, len(members), 2)``: the positions of ``members`` (a tensor of
        member indices, or a :func:`member_slice` of them), read from a strided view of the state.

        A slice is a view: no copy (the paper's running cost, a goal term and a pair term on the
        rollouts' ``(20, 512, 12)`` states: 334 against 414 µs with ``index_select``, the same
        values). Other members are gathered with one ``index_select``: on the 2-core development
        machine 35–68 µs there, against 131–254 µs for the same vectors as a matmul with a 0/1 map
        (MKL's path for a 2-column product is a slow one on that CPU).
        """
        positions = x.unflatten(-1, (self.n_members, self.nx_member))[..., self.position_dims]
        return positions[..., members, :] if isinstance(members, slice) else positions.index_select(-2, members)


def has_shifts(*shifts: Tensor) -> bool:
    """Whether a cost's constant shifts (offsets, bonuses) are subtracted and added: unless every one
    is 0 and no autograd tracks them, reverse or forward mode (settled once, no sync per call). Not
    whether their weighted sum is 0: that sum can cancel while the weights' gradient still needs
    the offsets (weights (1, 1), offsets (2, -2))."""
    return not untracked(*shifts) or any(bool((t != 0).any()) for t in shifts)


class SettledShifts:
    """What ``compute`` derives from a cost's shift tensors (offsets, bonuses, their weights): taken
    once and again only where one of them has been replaced, written in place (its version
    counter) or is tracked by autograd, so that a call pays no sync and no stale value is used
    (an offset set after construction, or made to require grad there, counts from then on; under
    autograd every call builds its own graph, which a second backward needs). A write through
    ``.data`` bypasses the version counter, as it bypasses autograd's own checks, and is not seen:
    write in place under ``torch.no_grad()`` instead."""

    def __init__(self, compute):
        self.compute = compute
        self.tensors: tuple[Tensor, ...] = ()  # held, so that their ids cannot be reused
        self.versions: tuple[int, ...] | None = None
        self.value = None

    def get(self, *tensors: Tensor):
        # Inference tensors have no version counter: theirs are derived on every call.
        if not untracked(*tensors) or any(t.is_inference() for t in tensors):
            return self.compute(*tensors)
        versions = tuple(t._version for t in tensors)
        same = len(tensors) == len(self.tensors) and all(a is b for a, b in zip(tensors, self.tensors, strict=True))
        if not same or versions != self.versions:
            self.tensors, self.versions, self.value = tensors, versions, self.compute(*tensors)
        return self.value


def _weighted_offsets(weights: Tensor, offsets: Tensor) -> Tensor | None:
    """``Σ weight·offset`` where the offsets shift the cost (:func:`has_shifts`), else ``None``."""
    return (weights * offsets).sum() if has_shifts(offsets) else None


def member_slice(members: Tensor) -> Tensor | slice:
    """``members`` as a slice where they are consecutive increasing indices (one member, say; none), else the tensor itself."""
    if members.numel() == 0:  # no terms: the cost is 0
        return slice(0, 0)
    first, n = int(members[0]), members.numel()
    consecutive = bool((members == torch.arange(first, first + n, device=members.device)).all())
    return slice(first, first + n) if consecutive else members


def _indices(name: str, value, device=None) -> Tensor:
    """Member indices as a long tensor; a fractional index is refused (``as_tensor(..., long)`` truncates it)."""
    raw = torch.as_tensor(value, device=device)
    if raw.is_floating_point() and not bool((raw == raw.round()).all()):
        raise ValueError(f"{name} must be whole member indices, got {raw.tolist()}")
    return raw.long()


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
        self.members = _indices("members", members, self.goals.device).reshape(-1)
        check_shape("members", self.members, (n,), " (one member per goal)")
        if bool(((self.members < 0) | (self.members >= self.n_members)).any()):
            raise ValueError(f"members must be in 0..{self.n_members - 1}, got {self.members.tolist()}")
        self.weights = _term_vector("weights", weights, n, self.goals)
        self.offsets = _term_vector("offsets", offsets, n, self.goals)
        self._constant = SettledShifts(_weighted_offsets)
        self._members = member_slice(self.members)

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        return self._shifted(planar_distance(self._positions(x, self._members), self.goals) @ self.weights)


class PairDistanceCost(_PositionCost):
    """``Σ_p weight_p · (‖p_i − p_j‖ − offset_p)`` over member pairs ``(i, j)``: ``(*B, M*nx_a) -> (*B,)``.

    Args:
        pairs: ``(P, 2)`` member positions (0-based, in subsystem order).
        weights, offsets: ``(P,)`` or scalars (the paper: weight 1.5, offset the initial distance).
    """

    def __init__(self, n_members, pairs, weights, offsets=0.0, *, nx_member=4, position_dims=(0, 1), dtype=None, device=None):
        super().__init__(n_members, nx_member, position_dims)
        self.pairs = _indices("pairs", pairs).reshape(-1, 2)
        if bool(((self.pairs < 0) | (self.pairs >= self.n_members)).any()) or bool((self.pairs[:, 0] == self.pairs[:, 1]).any()):
            raise ValueError(f"pairs must join two different members in 0..{self.n_members - 1}, got {self.pairs.tolist()}")
        like = as_float("weights", weights, dtype, device)
        self.pairs = self.pairs.to(like.device)
        self.weights = _term_vector("weights", like, self.pairs.shape[0], like)
        self.offsets = _term_vector("offsets", offsets, self.pairs.shape[0], like)
        self.first, self.second = self.pairs[:, 0].contiguous(), self.pairs[:, 1].contiguous()
        self._constant = SettledShifts(_weighted_offsets)
        self._first, self._second = member_slice(self.first), member_slice(self.second)

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        return self._shifted(planar_distance(self._positions(x, self._first), self._positions(x, self._second)) @ self.weights)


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
        check_finite("target", self.target)

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        d = x - self.target
        # A matmul with ones, not .sum(-1): on CPU a reduction over a short trailing axis is the
        # slow kind (measured 4.7× slower on (15, 500, 2) states).
        return 0.5 * (((d @ self.Q) * d) @ d.new_ones(self.nx))


class SumCost(TensorHolder):
    """The sum of running costs ``Σ_i q_i(x, t)``: ``(*B, nx) -> (*B,)``; its ``nx`` is its costs'
    (where they say it), so an estimator can name a mismatch."""

    def __init__(self, *costs):
        if not costs:
            raise ValueError("SumCost needs at least one cost")
        self.costs = list(costs)
        sizes = sorted({c.nx for c in costs if hasattr(c, "nx")})
        if len(sizes) > 1:
            raise ValueError(f"SumCost's costs act on states of different sizes nx = {sizes}")
        if sizes:
            self.nx = sizes[0]

    @property
    def time_invariant(self) -> bool:
        return all(getattr(c, "time_invariant", False) for c in self.costs)

    def __call__(self, x: Tensor, t: float = 0.0) -> Tensor:
        total = self.costs[0](x, t)
        for cost in self.costs[1:]:
            total = total + cost(x, t)
        return total
