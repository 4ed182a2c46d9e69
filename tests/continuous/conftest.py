"""Fixtures for the continuous-time tests (float64, fixed seeds)."""

import pytest
import torch


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)
