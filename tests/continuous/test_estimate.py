"""The effective sample size in log space against (Σw)²/Σw² computed directly."""

import math

import pytest
import torch

from torch_lsoc.continuous import effective_sample_size

from .oracles import F64


def test_ess_is_the_squared_sum_over_the_sum_of_squares_at_any_scale():
    w = torch.rand(3, 50, generator=torch.Generator().manual_seed(0), dtype=F64) + 0.01
    direct = w.sum(-1) ** 2 / (w**2).sum(-1)
    torch.testing.assert_close(effective_sample_size(w.log()), direct, rtol=1e-13, atol=0)
    # Log weights near -1e5 (the paper's scale) underflow exp; in log space the ESS is the same.
    torch.testing.assert_close(effective_sample_size(w.log() - 1e5), direct, rtol=1e-10, atol=0)
    # Equal weights: every sample counts (exp of 2 log 7 - log 7 rounds within a few ulp of 7).
    assert effective_sample_size(torch.zeros(7, dtype=F64)).item() == pytest.approx(7.0, rel=1e-15)
    one_hot = torch.full((7,), -math.inf, dtype=F64)
    one_hot[2] = 0.0
    assert effective_sample_size(one_hot).item() == pytest.approx(1.0, rel=1e-15)
