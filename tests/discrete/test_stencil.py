import math

import pytest
import torch

from torch_lsoc.discrete import GridStencil, KroneckerPassive, PassiveFactor, solve
from torch_lsoc.discrete._operator import Buffers, log_passive_apply
from torch_lsoc.models import GridWorld

from .oracles import PAPER_COMPONENTS, direct_log_z, paper_team
from .test_passive import _dense_reference


def blocked_wind(rows, cols, blocked, dtype=torch.float64):
    """Wind that never enters the ``blocked`` cells (0-based flat indices), with a per-cell bias
    so that weights differ across cells and moves; blocked cells only stay."""
    grid = GridWorld(rows, cols)
    P = grid.wind(dtype).clone()
    g = torch.Generator().manual_seed(rows * 31 + cols)
    P = P * (1 + torch.rand(P.shape, generator=g, dtype=dtype))
    P[:, blocked] = 0
    P[blocked, :] = 0
    P[blocked, blocked] = 1
    return P / P.sum(1, keepdim=True)


def test_stencil_keeps_the_matrix_and_its_weights():
    P = blocked_wind(4, 5, [6, 13])
    factor = GridStencil(P, 4, 5)
    torch.testing.assert_close(factor.dense(), P, rtol=1e-15, atol=0)
    assert factor.weights.shape == (5, 20, 1)
    assert factor.weights[:, 6].squeeze(-1).tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]  # blocked: stays
    assert factor.weights[1, 0].item() == 0 and factor.weights[3, 0].item() == 0  # corner: no up, no left
    assert torch.isneginf(factor.log_weights[1, 0]).all()
    moved = factor.to(dtype=torch.float32)
    assert isinstance(moved, GridStencil) and moved.weights.dtype == torch.float32


@pytest.mark.parametrize("rows, cols", [(4, 5), (1, 6), (6, 1), (3, 3)])
def test_stencil_mode_products_match_dense_logsumexp(monkeypatch, device, rows, cols):
    # Blocks of a few fibres, so that one product spans many blocks, some repaired, some not;
    # stencil products at any size.
    monkeypatch.setattr("torch_lsoc.discrete._operator.STENCIL_BLOCK", 64)
    monkeypatch.setattr("torch_lsoc.discrete._operator.JOINT_STENCIL_BLOCK", 64)
    monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", 0)
    n = rows * cols
    blocked = [n // 2] if n > 3 else []
    K = KroneckerPassive([GridStencil(blocked_wind(rows, cols, blocked), rows, cols), torch.eye(3, dtype=torch.float64)[[1, 2, 0]],
                          GridStencil(GridWorld(rows, cols).wind(torch.float64), rows, cols)])
    g = torch.Generator().manual_seed(n)
    # Values spanning 10⁵ in log (fibres whose shift underflows) and -inf entries, including
    # whole fibres and states whose every successor is -inf.
    log_v = torch.randn(2, n, 3, n, generator=g, dtype=torch.float64) * 10
    log_v[0, 0, 1, :] -= 1e5
    log_v[0, :, 2, 0] -= 1e5
    log_v[1, :, 0, min(1, n - 1)] = -math.inf
    log_v[1, n - 1] = -math.inf
    log_v[0, :, :, blocked] = -math.inf
    out = log_passive_apply(log_v.to(device), K.to(device)).cpu()
    ref = _dense_reference(log_v, K)
    finite = torch.isfinite(ref)
    assert torch.equal(finite, torch.isfinite(out))
    # Round-off of a few operations on values up to 1e5 in magnitude.
    torch.testing.assert_close(out[finite], ref[finite], rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_joint_path_applies_small_stencils_blockwise(monkeypatch, dtype):
    # Factors small enough for a dense matmul, on a tensor above the size where the joint path
    # takes the stencil instead: blocks of a few fibres, every mode, against the dense product.
    monkeypatch.setattr("torch_lsoc.discrete._operator.JOINT_STENCIL_MIN", 0)
    monkeypatch.setattr("torch_lsoc.discrete._operator.JOINT_STENCIL_BLOCK", 40)
    K = KroneckerPassive([GridStencil(blocked_wind(4, 5, [6, 13]), 4, 5), GridStencil(GridWorld(3, 3).wind(torch.float64), 3, 3),
                          GridStencil(blocked_wind(2, 3, [4]), 2, 3)])
    log_v = torch.randn(3, 20, 9, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 5
    log_v[1, 2] = -math.inf
    buffers = Buffers()
    out = log_passive_apply(log_v.to(dtype), K.to(dtype=dtype), buffers)
    assert buffers.joint_misses == 0  # the joint fast path, not the per-mode one
    ref = _dense_reference(log_v.to(dtype).double(), K)
    assert torch.equal(torch.isfinite(ref), torch.isfinite(out))
    # float64: round-off of a few operations on |log v| <= 30; float32: a few ulps of the shifted
    # logs, up to about 110 in magnitude where the products shift 80 nats below the max (ulp 7.6e-6).
    atol = {torch.float64: 1e-13, torch.float32: 3e-5}[dtype]
    finite = torch.isfinite(ref)
    torch.testing.assert_close(out.double()[finite], ref[finite], rtol=1e-13, atol=atol)


def test_stencil_float32_far_states(monkeypatch):
    monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", 0)
    wind = GridWorld(5, 5).wind(torch.float32)
    K = KroneckerPassive([GridStencil(wind, 5, 5)] * 2)
    log_v = torch.zeros(1, 25, 25)
    log_v[0, :, 12] = -1e5
    log_v[0, 12, :] = -2e5
    out = log_passive_apply(log_v, K)
    assert torch.isfinite(out).all()
    ref = _dense_reference(log_v.double(), K.to(dtype=torch.float64))
    torch.testing.assert_close(out.double(), ref, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("dense_max_states", [0, 128])  # stencil products, or dense matmuls for small factors
def test_stencil_solve_matches_dense_direct_solve(monkeypatch, dense_max_states):
    monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", dense_max_states)
    P = blocked_wind(3, 4, [5])
    K = KroneckerPassive([GridStencil(P, 3, 4), GridStencil(GridWorld(3, 4).wind(torch.float64), 3, 4)])
    g = torch.Generator().manual_seed(2)
    q = torch.rand(12, 12, generator=g, dtype=torch.float64) * 2
    boundary = torch.zeros(12, 12, dtype=torch.bool)
    boundary[0, :] = True
    boundary[:, 11] = True
    h = torch.rand(3, 12, 12, generator=g, dtype=torch.float64) * 5
    # Agent 1 on the blocked cell 5 stays there: it exits only where cell 5 is a boundary state.
    ref = direct_log_z(K.dense(), q, boundary, h)
    sol = solve(K, q, boundary, h)
    assert sol.converged
    # The solver's tolerance is 1e-12 relative in log space; |log_z| < 40 here.
    torch.testing.assert_close(sol.log_z, ref, rtol=0, atol=1e-10)


def test_grid_wind_factor_is_a_stencil():
    grid = GridWorld(5, 6)
    factor = grid.wind_factor(torch.float64)
    assert isinstance(factor, GridStencil) and (factor.rows, factor.cols) == (5, 6)
    torch.testing.assert_close(factor.dense(), grid.wind(torch.float64), rtol=0, atol=0)


def test_stencil_rejects_other_moves():
    P = GridWorld(3, 3).wind(torch.float64).clone()
    P[0] = 0
    P[0, 8] = 1  # corner to the opposite corner
    with pytest.raises(ValueError, match=r"P\[0, 8\] = 1 moves cell \(0, 0\) to \(2, 2\).*use PassiveFactor"):
        GridStencil(P, 3, 3)
    PassiveFactor(P)  # a general factor takes it
    with pytest.raises(ValueError, match="a 2×4 grid has 8 cells"):
        GridStencil(GridWorld(3, 3).wind(torch.float64), 2, 4)


@pytest.mark.parametrize("stencil", [True, False])
def test_joint_fast_path_matches_dense_logsumexp(monkeypatch, stencil):
    if stencil:  # stencil products; general factors take the dense matmul
        monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", 0)
    # Values within a few hundred of each other: one shift per task serves all modes.
    wind = GridWorld(3, 4).wind(torch.float64)
    factors = [GridStencil(blocked_wind(3, 4, [5]), 3, 4), GridStencil(wind, 3, 4)] if stencil else [PassiveFactor(wind)] * 2
    K = KroneckerPassive(factors + [torch.eye(3, dtype=torch.float64)[[1, 2, 0]]])
    g = torch.Generator().manual_seed(4)
    log_v = torch.randn(3, 12, 12, 3, generator=g, dtype=torch.float64) * 100
    log_v[2] -= 1e4  # each task has its own shift
    log_v[1, :, :, 0] = -math.inf  # states with no finite successor are exact too
    buffers = Buffers()
    out = log_passive_apply(log_v, K, buffers)
    assert buffers.joint_misses == 0
    ref = _dense_reference(log_v, K)
    torch.testing.assert_close(out, ref, rtol=1e-14, atol=1e-12)
    # Spread past the safe range: the per-mode path takes over, and is exact too.
    log_v[1, 0, 0, 1] += 2000
    out = log_passive_apply(log_v, K, buffers)
    assert buffers.joint_misses == 1
    torch.testing.assert_close(out, _dense_reference(log_v, K), rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("dense_max_states", [0, 128])
def test_team_solves_unchanged_against_general_factors(monkeypatch, dense_max_states):
    monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", dense_max_states)
    # GridTeam builds stencil factors; the same subsystems with general factors take the
    # gathered/dense per-mode paths of PassiveFactor. Both stop at 1e-12 relative in log space.
    team = paper_team()
    for central, sub in team.subsystems.items():
        h = torch.stack([team.final_cost(central, c, 100.0) for c in PAPER_COMPONENTS])
        assert all(isinstance(f, GridStencil) for f in sub.passive.factors)
        general = KroneckerPassive([PassiveFactor(f.dense()) for f in sub.passive.factors])
        ours, before = solve(sub.passive, sub.q, sub.boundary, h), solve(general, sub.q, sub.boundary, h)
        assert ours.converged and before.converged
        rel = ((ours.log_z - before.log_z).abs() / (1 + before.log_z.abs())).max().item()
        assert rel < 1e-10, (central, rel)
