"""Team dynamics: members stacked into one joint state, a block-diagonal B, homogeneous and heterogeneous alike."""

import torch

from torch_lsoc.continuous import LinearSDE, TeamDynamics, euler_maruyama_step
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
        g = torch.randn(2, 5, 7, team.nx, generator=gen, dtype=F64)  # a leading task axis, as controls of F gradients have
        torch.testing.assert_close(team.control_adjoint(x, g), (b.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1), rtol=1e-14, atol=1e-14)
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
    g = torch.randn(3, 4, 12, generator=gen, dtype=F64)
    assert torch.equal(fast.control_adjoint(x, g), slow.control_adjoint(x, g))


def test_a_teams_horizon_is_its_members_step_by_step_or_in_their_closed_form():
    gen = torch.Generator().manual_seed(2)
    x0 = torch.randn(5, 12, generator=gen, dtype=F64)
    controls = torch.randn(7, 5, 6, generator=gen, dtype=F64)
    fast, slow = TeamDynamics.replicate(Unicycle(), 3), TeamDynamics([Unicycle(), Unicycle(), Unicycle()])
    by_steps = [x0]
    for n in range(7):  # the unicycle's Euler step written out: x + dt (v cos φ, v sin φ, a, ω) per member
        x = by_steps[-1].unflatten(-1, (3, 4))
        v = controls[n].unflatten(-1, (3, 2))
        velocity = torch.stack((x[..., 2] * torch.cos(x[..., 3]), x[..., 2] * torch.sin(x[..., 3]), v[..., 0], v[..., 1]), -1)
        by_steps.append((x + 0.1 * velocity).flatten(-2))
    # A step loop either way: the two differ only where x + dt·v rounds once or twice (float64, |x| < 10).
    torch.testing.assert_close(fast.integrate(x0, controls, 0.0, 0.1), torch.stack(by_steps), rtol=1e-14, atol=1e-14)
    # One member at a time or all at once: the same closed form on matmuls of other shapes, whose
    # summation order may differ with the CPU's kernels (float64 round-off, |x| < 10).
    torch.testing.assert_close(slow.integrate(x0, controls, 0.0, 0.1), fast.integrate(x0, controls, 0.0, 0.1), rtol=0, atol=1e-14)
    linear = TeamDynamics.replicate(LinearSDE(torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=F64), torch.eye(2, dtype=F64)), 3)
    x0, controls = x0[:, :6], controls
    by_steps = [x0]
    for n in range(7):
        by_steps.append(euler_maruyama_step(linear, by_steps[-1], 0.1 * n, controls[n], 0.1))
    # The closed form (powers of I + A dt, one matmul) against the steps: a few ulps per step (float64).
    torch.testing.assert_close(linear.integrate(x0, controls, 0.0, 0.1), torch.stack(by_steps), rtol=1e-13, atol=1e-13)
