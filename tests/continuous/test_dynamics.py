"""Dynamics: the linear SDE built in one dtype and converted to another."""

import torch

from torch_lsoc.continuous import LinearSDE

from .oracles import F64


def test_linear_sde_follows_dtype_via_to():
    sde = LinearSDE.brownian(2, dtype=F64).to(torch.float32)
    assert sde.dtype == torch.float32 and sde.A.dtype == torch.float32
    assert sde.drift(torch.ones(3, 2), 0.0).dtype == torch.float32
