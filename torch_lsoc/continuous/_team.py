"""Stacking of per-agent models into a subsystem or team: block-diagonal ``B``, stacked state.

A team of ``M`` members with states ``(*B, nx_a)`` has the stacked state ``(*B, M*nx_a)`` (member
order = the subsystem's member order, by agent id) and control ``(*B, M*nu_a)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ._dynamics import ControlAffineSDE


class TeamDynamics(ControlAffineSDE):
    """Independent members stacked into one control-affine model.

    Members interact only through costs (the paper's setting). When every member is the same
    object the model reshapes ``(*B, M*nx_a) -> (*B, M, nx_a)`` and calls it once; otherwise it
    loops over the (few) members.

    Args:
        members: per-member models, in subsystem order.
    """

    def __init__(self, members: Sequence[ControlAffineSDE]):
        members = tuple(members)
        if not members:
            raise ValueError("a team needs at least one member model")
        self.members = members
        self.n_members = len(members)
        nx = [m.nx for m in members]
        nu = [m.nu for m in members]
        self.nx, self.nu = sum(nx), sum(nu)
        x_ends, u_ends = torch.tensor(nx).cumsum(0).tolist(), torch.tensor(nu).cumsum(0).tolist()
        self.state_slices = tuple(slice(e - n, e) for e, n in zip(x_ends, nx, strict=True))
        self.control_slices = tuple(slice(e - n, e) for e, n in zip(u_ends, nu, strict=True))
        self._homogeneous = all(m is members[0] for m in members)

    @classmethod
    def replicate(cls, member: ControlAffineSDE, n_members: int) -> TeamDynamics:
        """``n_members`` copies of one model (the fast, reshaping path)."""
        return cls([member] * int(n_members))

    def drift(self, x: Tensor, t: float) -> Tensor:
        """``(*B, M*nx_a) -> (*B, M*nx_a)``."""
        if self._homogeneous:
            return self.members[0].drift(x.unflatten(-1, (self.n_members, -1)), t).flatten(-2)
        return torch.cat([m.drift(x[..., s], t) for m, s in zip(self.members, self.state_slices, strict=True)], dim=-1)

    def control_matrix(self, x: Tensor) -> Tensor:
        """Block-diagonal ``(*B, M*nx_a) -> (*B, M*nx_a, M*nu_a)``."""
        out = x.new_zeros(*x.shape[:-1], self.nx, self.nu)
        for m, xs, us in zip(self.members, self.state_slices, self.control_slices, strict=True):
            out[..., xs, us] = m.control_matrix(x[..., xs])
        return out

    def apply_control(self, x: Tensor, v: Tensor) -> Tensor:
        """``(*B, nx), (*B, nu) -> (*B, nx)``, member by member (no block-diagonal matrix is built)."""
        if self._homogeneous:
            shape = (self.n_members, -1)
            return self.members[0].apply_control(x.unflatten(-1, shape), v.unflatten(-1, shape)).flatten(-2)
        return torch.cat(
            [m.apply_control(x[..., xs], v[..., us]) for m, xs, us in zip(self.members, self.state_slices, self.control_slices, strict=True)],
            dim=-1,
        )

    def control_adjoint(self, x: Tensor, g: Tensor) -> Tensor:
        """``B(x)ᵀ g``: ``(*B, nx), (*S, *B, nx) -> (*S, *B, nu)``, member by member."""
        if self._homogeneous:
            shape = (self.n_members, -1)
            return self.members[0].control_adjoint(x.unflatten(-1, shape), g.unflatten(-1, shape)).flatten(-2)
        return torch.cat(
            [m.control_adjoint(x[..., xs], g[..., xs]) for m, xs in zip(self.members, self.state_slices, strict=True)], dim=-1
        )

    def velocity(self, x: Tensor, t: float, v: Tensor) -> Tensor:
        """``(*B, nx), (*B, nu) -> (*B, nx)``, member by member."""
        if self._homogeneous:
            shape = (self.n_members, -1)
            return self.members[0].velocity(x.unflatten(-1, shape), t, v.unflatten(-1, shape)).flatten(-2)
        return torch.cat(
            [m.velocity(x[..., xs], t, v[..., us]) for m, xs, us in zip(self.members, self.state_slices, self.control_slices, strict=True)],
            dim=-1,
        )

    def integrate(self, x0: Tensor, controls: Tensor, t0: float, dt: float) -> Tensor:
        """``(*B, M*nx_a), (T, *B, M*nu_a) -> (T+1, *B, M*nx_a)``: identical members integrate as one
        batch (their own closed form where they have one); mixed members step by step."""
        if not self._homogeneous:
            return super().integrate(x0, controls, t0, dt)
        shape = (self.n_members, -1)
        x0 = x0.expand(*controls.shape[1:-1], self.nx)
        return self.members[0].integrate(x0.unflatten(-1, shape), controls.unflatten(-1, shape), t0, dt).flatten(-2)

    def __repr__(self) -> str:
        return f"TeamDynamics({list(self.members)})"
