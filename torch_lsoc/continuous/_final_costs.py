"""Final costs of ``F`` tasks at once: ``h(x) : (*B, nx) -> (F, *B)``.

Component tasks differ only in their final cost (Theorem 2), so one object evaluates all of them
on the shared rollouts. :class:`ComposedFinalCost` is Theorem 2's composite
``h = −λ log Σ_f w̃_f exp(−h^f/λ)`` as a one-task final cost.
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf
from torch import Tensor

from .._compose import check_log_weights, compose_final_cost
from .._validate import TensorHolder, as_float, as_vector, check_finite, check_positive_float, check_shape
from ._costs import SettledShifts, has_shifts, member_positions, planar_distance, planar_norm, position_slice


def _per_task(name: str, value, n: int, like: Tensor) -> Tensor:
    return as_vector(name, value, n, like, " (one per task)")


def _distance_cost_and_grad(offset: Tensor, scale: Tensor, c: Tensor, bonus: Tensor, nx_member: int, position_dims: slice) -> tuple[Tensor, Tensor]:
    """``Σ_m [(d/2)(‖o_m‖ − c) + α]`` of member offsets ``o (*B, M, 2)`` from their targets, and its
    gradient in the stacked state ``(*B, M*nx_member)`` (zeros off the positions; ``0`` on a target,
    as autograd gives). ``scale``, ``c``, ``bonus`` broadcast against ``(*B, M)``."""
    distance = planar_norm(offset)
    h = (0.5 * scale * (distance - c) + bonus).sum(-1)
    # o/‖o‖ from o scaled by its larger coordinate: ‖o‖ itself is 0 where o² underflows (|o| < 1e-154
    # in float64, 4e-23 in float32), and o/tiny there is ~1e14 or more, not a unit vector.
    tiny = torch.finfo(offset.dtype).tiny
    scaled = offset / torch.maximum(offset[..., 0].abs(), offset[..., 1].abs()).clamp_min(tiny).unsqueeze(-1)
    unit = scaled / planar_norm(scaled).clamp_min(tiny).unsqueeze(-1)
    position_grad = (0.5 * scale).unsqueeze(-1) * unit
    grad = nnf.pad(position_grad, (position_dims.start, nx_member - position_dims.stop))  # zeros off the positions
    return h, grad.flatten(-2)


class QuadraticFinalCost(TensorHolder):
    """``h^f(x) = ½ (x − g_f)ᵀ Q_f (x − g_f)``: ``(*B, nx) -> (F, *B)``.

    Give ``Q_f`` in exactly one of three forms, each with its own argument so that no shape can
    be read as another (an ``(F, nx)`` stack of diagonals and a shared ``(nx, nx)`` matrix have
    the same shape when ``F == nx``):

    Args:
        targets: ``(F, nx)`` task targets ``g_f``.
        weight: ``Q_f = w_f I``: a scalar, or ``(F,)`` one per task.
        diagonal: ``Q_f = diag(d_f)``: ``(nx,)`` shared by the tasks, or ``(F, nx)`` one per task.
        matrix: ``Q_f``: ``(nx, nx)`` shared by the tasks, or ``(F, nx, nx)`` one per task.
    """

    def __init__(self, targets, weight=None, *, diagonal=None, matrix=None, dtype=None, device=None):
        self.targets = as_float("targets", targets, dtype, device)
        check_shape("targets", self.targets, (None, None), " (F, nx)")
        check_finite("targets", self.targets)
        self.n_tasks, self.nx = self.targets.shape
        F, nx = self.n_tasks, self.nx
        given = {name: v for name, v in (("weight", weight), ("diagonal", diagonal), ("matrix", matrix)) if v is not None}
        if len(given) != 1:
            raise ValueError(f"give Q_f as exactly one of weight=, diagonal= or matrix=, got {sorted(given) or 'none'}")
        (form, value), = given.items()
        w = as_float(form, value, self.targets.dtype, self.targets.device)
        if form == "weight":
            if w.ndim > 1:
                raise ValueError(
                    f"weight must be a scalar or (F,) = ({F},) (Q_f = w_f I), got {tuple(w.shape)}: pass diagonals as "
                    "diagonal= ((nx,) or (F, nx)) and full matrices as matrix= ((nx, nx) or (F, nx, nx))"
                )
            w = w.expand(F) if w.ndim == 0 else w
            check_shape("weight", w, (F,), " (one scalar per task)")
            w = torch.diag_embed(w[:, None].expand(F, nx))
        elif form == "diagonal":
            if w.ndim not in (1, 2):
                raise ValueError(f"diagonal must be (nx,) = ({nx},) or (F, nx) = ({F}, {nx}), got {tuple(w.shape)}")
            w = w.expand(F, nx) if w.ndim == 1 else w
            check_shape("diagonal", w, (F, nx), f" ((nx,) = ({nx},) shared, or (F, nx) = ({F}, {nx}))")
            w = torch.diag_embed(w)
        else:
            if w.ndim not in (2, 3):
                raise ValueError(f"matrix must be (nx, nx) = ({nx}, {nx}) or (F, nx, nx) = ({F}, {nx}, {nx}), got {tuple(w.shape)}")
            w = w.expand(F, nx, nx) if w.ndim == 2 else w
            check_shape("matrix", w, (F, nx, nx), f" ((nx, nx) = ({nx}, {nx}) shared, or (F, nx, nx) = ({F}, {nx}, {nx}))")
        check_finite(form, w)
        self.weight = w

    def _offsets(self, x: Tensor) -> Tensor:
        """``x − g_f (F, *B, nx)``."""
        return x.unsqueeze(0) - self.targets.reshape(self.n_tasks, *(1,) * (x.ndim - 1), self.nx)

    def _times(self, d: Tensor, matrix: Tensor) -> Tensor:
        """``M_f d`` for offsets ``d (F, *B, nx)`` and matrices ``M (F, nx, nx)``: one ``(B, nx) @ (nx, nx)``
        product per task over the flattened batch. Broadcasting ``M`` against the batch instead makes
        a batched matrix-vector product per point, ~20× slower at nx = 100."""
        return (d.reshape(self.n_tasks, -1, self.nx) @ matrix.transpose(-1, -2)).reshape(d.shape)

    def __call__(self, x: Tensor) -> Tensor:
        d = self._offsets(x)
        return 0.5 * ((self._times(d, self.weight) * d) @ d.new_ones(self.nx))  # see QuadraticCost

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``h (F, *B)`` and ``∇h = ½(Q_f + Q_fᵀ)(x − g_f) (F, *B, nx)`` in closed form (plain tensor
        operations: a learned value's Hessian products differentiate it in forward mode); ``∇h`` in
        ``x``'s dtype, as autograd gives it."""
        d = self._offsets(x)
        grad = self._times(d, 0.5 * (self.weight + self.weight.transpose(-1, -2)))  # dᵀQd = dᵀ·sym(Q)·d
        return 0.5 * ((grad * d) @ d.new_ones(self.nx)), grad.to(x.dtype)


class DistanceFinalCost(TensorHolder):
    """The paper's final cost, per member summed: ``h^f = Σ_m [(d_f/2)(‖p_m − p^{d,f}_m‖ − c_f) + α_f]``.

    Shapes ``(*B, M*nx_a) -> (F, *B)``.

    Args:
        targets: ``(F, M, 2)`` target position of every member in every task.
        scale, offset, bonus: ``d``, ``c``, ``α`` as scalars or ``(F,)``.
        nx_member, position_dims: the member state size and its position indices (two adjacent, below ``nx_member``).
    """

    def __init__(self, targets, scale, offset=0.0, bonus=0.0, *, nx_member=4, position_dims=(0, 1), dtype=None, device=None):
        self.targets = as_float("targets", targets, dtype, device)
        check_shape("targets", self.targets, (None, None, 2), " (F, M, 2)")
        check_finite("targets", self.targets)
        self.n_tasks, self.n_members = self.targets.shape[:2]
        self.nx_member = int(nx_member)
        self.nx = self.n_members * self.nx_member
        self.position_dims = position_slice(position_dims, self.nx_member)
        self.scale = _per_task("scale", scale, self.n_tasks, self.targets)
        self.offset = _per_task("offset", offset, self.n_tasks, self.targets)
        self.bonus = _per_task("bonus", bonus, self.n_tasks, self.targets)
        # With every offset and bonus 0 (and no derivative wanted of them) a call subtracts and adds
        # nothing, the same numbers; settled until one of them changes.
        self._offset_or_bonus = SettledShifts(has_shifts)

    def __call__(self, x: Tensor) -> Tensor:
        lead = x.ndim - 1
        p = member_positions(x, self.n_members, self.nx_member, self.position_dims).unsqueeze(0)
        shape = (self.n_tasks,) + (1,) * lead
        distance = planar_distance(p, self.targets.reshape(*shape, self.n_members, 2))
        half_scale = 0.5 * self.scale.reshape(*shape, 1)
        if not self._offset_or_bonus.get(self.offset, self.bonus):
            return (half_scale * distance).sum(-1)
        return (half_scale * (distance - self.offset.reshape(*shape, 1)) + self.bonus.reshape(*shape, 1)).sum(-1)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``h (F, *B)`` and ``∇h (F, *B, nx)`` in closed form (``0`` on a target, as autograd gives)."""
        shape = (self.n_tasks,) + (1,) * (x.ndim - 1)
        offset = member_positions(x, self.n_members, self.nx_member, self.position_dims).unsqueeze(0) - self.targets.reshape(*shape, self.n_members, 2)
        return _distance_cost_and_grad(offset, self.scale.reshape(*shape, 1), self.offset.reshape(*shape, 1), self.bonus.reshape(*shape, 1),
                                       self.nx_member, self.position_dims)


class ComposedFinalCost(TensorHolder):
    """Theorem 2's composite ``h = −λ log Σ_f w̃_f exp(−h^f/λ)`` of an ``F``-task final cost: ``(*B, nx) -> (1, *B)``.

    Args:
        components: an ``F``-task final cost.
        log_weights: ``(F,)`` log task weights (e.g. :func:`torch_lsoc._compose.kernel_log_weights`),
            each finite or ``-inf``, not all ``-inf``.
        lam: the temperature ``λ`` of the controller that uses it.
    """

    def __init__(self, components, log_weights: Tensor, lam: float = 1.0):
        self.components = components
        self.n_tasks = 1
        self.nx = components.nx
        self.lam = check_positive_float("lam", lam)
        self.log_weights = check_log_weights(log_weights, components.n_tasks, components.dtype, components.device)

    def __call__(self, x: Tensor) -> Tensor:
        return compose_final_cost(self.components(x), self.log_weights, self.lam, checked=True).unsqueeze(0)


class TargetDistanceFinalCost(TensorHolder):
    """The paper's final cost with the members' targets as an input, for target-conditioned values.

    ``h(x; c) = Σ_m [(d/2)(‖p_m − c_m‖ − c₀) + α]`` with ``c = (c_1, …, c_M)`` the stacked member
    targets: ``(*B, M*nx_a), (*B, 2M) -> (*B,)``. :meth:`tasks` fixes ``F`` target vectors and
    gives the :class:`DistanceFinalCost` of those tasks.

    Args:
        n_members: ``M``; scale, offset, bonus: ``d``, ``c₀``, ``α`` (scalars, shared by every task).
        nx_member, position_dims: the member state size and its position indices (two adjacent, below ``nx_member``).
    """

    def __init__(self, n_members: int, scale, offset=0.0, bonus=0.0, *, nx_member=4, position_dims=(0, 1), dtype=None, device=None):
        self.n_members, self.nx_member = int(n_members), int(nx_member)
        self.nx, self.n_params = self.n_members * self.nx_member, 2 * self.n_members
        self.position_dims = position_slice(position_dims, self.nx_member)
        self.scale = as_float("scale", scale, dtype, device)
        self.offset = as_float("offset", offset, self.scale.dtype, self.scale.device)
        self.bonus = as_float("bonus", bonus, self.scale.dtype, self.scale.device)
        for name in ("scale", "offset", "bonus"):
            check_shape(name, getattr(self, name), ())
            check_finite(name, getattr(self, name))

    def __call__(self, x: Tensor, params: Tensor) -> Tensor:
        p = member_positions(x, self.n_members, self.nx_member, self.position_dims)
        distance = torch.linalg.vector_norm(p - params.unflatten(-1, (self.n_members, 2)), dim=-1)
        return (0.5 * self.scale * (distance - self.offset) + self.bonus).sum(-1)

    def value_and_grad(self, x: Tensor, params: Tensor) -> tuple[Tensor, Tensor]:
        """``h (*B)`` and ``∇_x h (*B, nx)`` in closed form (``0`` on a target, as autograd gives)."""
        offset = member_positions(x, self.n_members, self.nx_member, self.position_dims) - params.unflatten(-1, (self.n_members, 2))
        return _distance_cost_and_grad(offset, self.scale, self.offset, self.bonus, self.nx_member, self.position_dims)

    def tasks(self, params: Tensor) -> DistanceFinalCost:
        """The ``F``-task final cost at targets ``params (F, 2M)``."""
        return DistanceFinalCost(params.unflatten(-1, (self.n_members, 2)), self.scale, self.offset, self.bonus,
                                 nx_member=self.nx_member, position_dims=(self.position_dims.start, self.position_dims.stop - 1))
