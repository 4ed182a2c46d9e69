"""The unicycle: drift and control matrix in closed form."""

import math

import torch

from torch_lsoc.models import Unicycle

F64 = torch.float64


def test_unicycle_drift_and_control_matrix():
    x = torch.tensor([[1.0, 2.0, 0.5, math.pi / 3], [0.0, 0.0, -2.0, 0.0]], dtype=F64)
    f = Unicycle().drift(x, 0.0)
    assert torch.allclose(f, torch.tensor([[0.25, 0.5 * math.sqrt(3) / 2, 0, 0], [-2.0, 0, 0, 0]], dtype=F64))
    b = Unicycle().control_matrix(x)
    assert b.shape == (2, 4, 2) and b.dtype == F64
    v = torch.tensor([[0.3, -0.1], [1.0, 2.0]], dtype=F64)
    assert torch.equal(Unicycle().apply_control(x, v), (b @ v.unsqueeze(-1)).squeeze(-1))
    g = torch.randn(3, 2, 4, dtype=F64)  # F = 3 gradients at the two states
    assert torch.equal(Unicycle().control_adjoint(x, g), (b.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1))
