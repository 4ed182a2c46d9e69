"""The entry points' random streams: one seeded generator per stream, on the run's device."""

from __future__ import annotations

import torch
from torch import Tensor


def stream(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A generator seeded with ``seed`` on ``device`` (the library draws on its tensors' device,
    so the generator must live there; another device's stream differs from the CPU's)."""
    return torch.Generator(device=device).manual_seed(seed)


def one_hot_log_weights(n_tasks: int, f: int, like: Tensor) -> Tensor:
    """``(n_tasks,)`` log-weights that pick task ``f`` alone (0 there, -inf elsewhere), like ``like``."""
    out = torch.full((n_tasks,), -torch.inf, dtype=like.dtype, device=like.device)
    out[f] = 0.0
    return out
