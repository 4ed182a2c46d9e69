import math

import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, PassiveFactor
from torch_lsoc.discrete._operator import log_passive_apply
from torch_lsoc.models import GridWorld

from .oracles import random_stochastic


def test_factor_round_trip_dense_and_sparse():
    P = random_stochastic(7, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(PassiveFactor(P).dense(), P, rtol=1e-15, atol=0)
    torch.testing.assert_close(PassiveFactor(P.to_sparse()).dense(), P, rtol=1e-15, atol=0)
    torch.testing.assert_close(PassiveFactor(P.to_sparse_csr()).dense(), P, rtol=1e-15, atol=0)


def test_grid_wind():
    P = GridWorld(5, 5).wind(torch.float64)
    assert torch.allclose(P.sum(1), torch.ones(25, dtype=P.dtype))
    assert P[0, 0] == pytest.approx(1 / 3) and P[12, 12] == pytest.approx(1 / 5)  # corner, centre
    assert PassiveFactor(P).max_successors == 5


@pytest.mark.parametrize(
    "matrix, error, message",
    [
        (torch.tensor([[0.5, 0.4], [0.0, 1.0]], dtype=torch.float64), ValueError, "row 0 sums to 0.9"),
        (torch.tensor([[1.5, -0.5], [0.0, 1.0]], dtype=torch.float64), ValueError, "non-negative"),
        (torch.ones(2, 3, dtype=torch.float64) / 3, ValueError, "square"),
        (torch.tensor([[1, 0], [0, 1]]), TypeError, "float32 or float64"),
        (torch.tensor([[float("nan"), 1.0], [0.0, 1.0]], dtype=torch.float64), ValueError, "NaN"),
    ],
)
def test_bad_factors(matrix, error, message):
    with pytest.raises(error, match=message):
        PassiveFactor(matrix)


def test_mixed_dtypes_rejected():
    with pytest.raises(TypeError, match="share dtype"):
        KroneckerPassive([torch.eye(2, dtype=torch.float64), torch.eye(2, dtype=torch.float32)])


def _dense_reference(log_v, K):
    lead = log_v.shape[: log_v.ndim - len(K.state_shape)]
    v = log_v.reshape(*lead, -1)
    shift = v.amax(-1, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, 0)
    # Per-output-state exact reference: logsumexp over all joint successors with log p̄.
    logp = torch.where(K.dense() > 0, K.dense().log(), -math.inf)
    out = torch.logsumexp(logp + v[..., None, :], dim=-1)
    return out.reshape(log_v.shape)


@pytest.mark.parametrize("repair_all", [0.0, 1.0])  # repair every state in one pass, or state by state
@pytest.mark.parametrize("dense_max", [0, 128])  # force the gathered path, then the matmul path
def test_mode_products_match_dense_logsumexp(monkeypatch, device, dense_max, repair_all):
    monkeypatch.setattr("torch_lsoc.discrete._operator.DENSE_MAX_STATES", dense_max)
    monkeypatch.setattr("torch_lsoc.discrete._operator.REPAIR_ALL_FRACTION", repair_all)
    g = torch.Generator().manual_seed(0)
    K = KroneckerPassive([random_stochastic(s, generator=g) for s in (4, 3, 5)]).to(device)
    # Values spanning 10⁵ in log (as on the paper's obstacle states), with -inf entries: exercises
    # the exact repair of fibres whose shift underflows.
    log_v = torch.randn(2, 4, 3, 5, generator=g, dtype=torch.float64) * 10
    log_v[0, 1, 2, :] -= 1e5
    log_v[1, :, 0, 1] = -math.inf
    log_v[1, 3] = -math.inf
    out = log_passive_apply(log_v.to(device), K).cpu()
    ref = _dense_reference(log_v, K.to("cpu"))
    finite = torch.isfinite(ref)
    assert torch.equal(finite, torch.isfinite(out))
    # Round-off of a few operations on values up to 1e5 in magnitude.
    torch.testing.assert_close(out[finite], ref[finite], rtol=1e-13, atol=1e-12)


def test_mode_products_float32_far_states():
    K = KroneckerPassive([GridWorld(5, 5).wind(torch.float32)] * 2)
    log_v = torch.zeros(1, 25, 25)
    log_v[0, :, 12] = -1e5  # a fibre spanning 1e5: a per-slice exp-matmul-log would give -inf
    log_v[0, 12, :] = -2e5
    out = log_passive_apply(log_v, K)
    assert torch.isfinite(out).all()
    ref = _dense_reference(log_v.double(), K.to(dtype=torch.float64))
    torch.testing.assert_close(out.double(), ref, rtol=1e-6, atol=1e-5)
