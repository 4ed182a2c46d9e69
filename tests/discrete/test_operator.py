"""The joint operator in log space: the joint fast path and the per-mode path against the dense logsumexp,
whatever the span of log_v, and the reused buffers changing nothing."""

import math

import torch

from torch_lsoc.discrete import GridStencil, KroneckerPassive
from torch_lsoc.discrete._operator import Buffers, log_passive_apply
from torch_lsoc.models import GridWorld

from .oracles import random_stochastic
from .test_passive import _dense_reference

F64 = torch.float64


def operator():
    g = torch.Generator().manual_seed(7)
    return KroneckerPassive([random_stochastic(5, generator=g), GridStencil(GridWorld(2, 3).wind(F64), 2, 3),
                             random_stochastic(4, generator=g)]), g


def test_both_paths_are_exact_per_state_at_any_span():
    passive, g = operator()
    for span in (1.0, 50.0, 1e4):  # 1e4: far beyond one shift's exp range, so the exact repair must act
        log_v = torch.randn(2, 5, 6, 4, generator=g, dtype=F64) * span
        log_v[0, 1] = -math.inf  # states no successor of which is finite
        expected = _dense_reference(log_v, passive)
        joint = log_passive_apply(log_v, passive, Buffers())
        per_mode = Buffers()
        per_mode.joint_skip = 1  # the next call goes straight to the per-mode path
        for out in (joint, log_passive_apply(log_v, passive, per_mode)):
            assert torch.equal(torch.isfinite(out), torch.isfinite(expected))
            finite = torch.isfinite(expected)
            assert bool(((out - expected).abs()[finite] <= 1e-12 * (1 + expected.abs()[finite])).all()), span


def test_a_reused_pool_gives_the_same_numbers_as_a_fresh_one():
    passive, g = operator()
    pool = Buffers()
    for _ in range(3):
        log_v = torch.randn(3, 5, 6, 4, generator=g, dtype=F64) * 20
        assert torch.equal(log_passive_apply(log_v, passive, pool), log_passive_apply(log_v, passive, Buffers()))
    assert len(pool.free) <= 4  # the pool keeps at most POOL_SIZE tensors


def test_float32_past_its_exp_range_takes_the_joint_path_in_float64(monkeypatch):
    """A float32 spread wider than float32's exp range (here ±100 nats) fails the float32 joint path; the
    product then runs in float64 and is float32's rounding of the exact one, in every later call too."""
    from torch_lsoc.discrete import _operator

    passive, g = operator()
    calls = []
    wide = _operator._wide_joint_apply
    monkeypatch.setattr(_operator, "_wide_joint_apply", lambda *a: calls.append(1) or wide(*a))
    pool = Buffers()
    for _ in range(2):
        log_v = torch.randn(2, 5, 6, 4, generator=g, dtype=F64) * 100
        log_v[0, 1] = -math.inf
        expected = _dense_reference(log_v, passive)
        out = log_passive_apply(log_v.float(), passive.to(dtype=torch.float32), pool)
        assert out.dtype == torch.float32 and torch.equal(torch.isfinite(out), torch.isfinite(expected))
        finite = torch.isfinite(expected)
        # The inputs' float32 rounding (|log_v| <= 400: 2.4e-5 absolute) carried through, then one more rounding.
        assert bool(((out.double() - expected).abs()[finite] <= 1e-4 * (1 + expected.abs()[finite])).all())
    assert pool.go_wide and len(calls) == 2


def test_float32_joint_path_trusts_sums_down_to_e_minus_138_of_the_max(monkeypatch):
    """With its shift 80 below the max, float32's joint path holds a spread of 100 nats by itself
    (once the spread passed 58 it had to leave float32), exactly, and without overflow at the max."""
    from torch_lsoc.discrete import _operator

    def no_wide(*a):
        raise AssertionError("the float32 joint path should have held this spread")

    monkeypatch.setattr(_operator, "_wide_joint_apply", no_wide)
    # Moves to neighbouring cells only, and a ramp of 9 nats per cell: the far end's successors are
    # all 90-99 below the max, so a shift at the max cannot hold them in float32.
    g = torch.Generator().manual_seed(3)
    passive = KroneckerPassive([GridStencil(GridWorld(1, 12).wind(F64), 1, 12), random_stochastic(3, generator=g)])
    ramp = 50.0 - 9.0 * torch.arange(12, dtype=F64)
    log_v = (ramp.reshape(1, 12, 1) + torch.rand(2, 12, 3, generator=g, dtype=F64)).contiguous()
    pool = Buffers()
    out = log_passive_apply(log_v.float(), passive.to(dtype=torch.float32), pool)
    expected = _dense_reference(log_v, passive)
    assert pool.joint_misses == 0 and not pool.go_wide and bool(torch.isfinite(out).all())
    # float32 rounding of inputs up to 51 (3.8e-6 absolute) carried through, then one more rounding.
    assert bool(((out.double() - expected).abs() <= 2e-5 * (1 + expected.abs())).all())
