"""Team dynamics: members stacked into one joint state, a block-diagonal B, homogeneous and heterogeneous alike."""

import torch

from torch_lsoc.continuous import LinearSDE, TeamDynamics
from torch_lsoc.models import Unicycle

from .oracles import F64


def test_team_is_block_diagonal_and_matches_members():
    gen = torch.Generator().manual_seed(0)
    linear = LinearSDE(torch.randn(3, 3, generator=gen, dtype=F64), torch.randn(3, 1, generator=gen, dtype=F64))
    for team in (TeamDynamics.replicate(Unicycle(), 3), TeamDynamics([Unicycle(), linear, Unicycle()])):
        x = torch.randn(5, 7, team.nx, generator=gen, dtype=F64)
        v = torch.randn(5, 7, team.nu, generator=gen, dtype=F64)
        b = team.control_matrix(x)
        assert b.shape == (5, 7, team.nx, team.nu)
        assert torch.allclose(team.apply_control(x, v), (b @ v.unsqueeze(-1)).squeeze(-1), atol=1e-14)
        for m, xs, us in zip(team.members, team.state_slices, team.control_slices, strict=True):
            assert torch.equal(team.drift(x, 0.0)[..., xs], m.drift(x[..., xs], 0.0))
            assert torch.equal(b[..., xs, us], m.control_matrix(x[..., xs]))
            off = b[..., xs, :].clone()
            off[..., us] = 0
            assert torch.all(off == 0)


def test_homogeneous_and_heterogeneous_paths_agree():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(4, 12, generator=gen, dtype=F64)
    v = torch.randn(4, 6, generator=gen, dtype=F64)
    fast, slow = TeamDynamics.replicate(Unicycle(), 3), TeamDynamics([Unicycle(), Unicycle(), Unicycle()])
    assert torch.equal(fast.drift(x, 0.0), slow.drift(x, 0.0))
    assert torch.equal(fast.apply_control(x, v), slow.apply_control(x, v))
