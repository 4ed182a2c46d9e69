"""Where training paths start (states and times) and which tasks a conditioned network sees.

Shapes: ``n`` paths, ``nx`` state dim, ``p`` task parameters.
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import Tensor

from ..._validate import TensorHolder, as_float, check_finite, check_shape


class StartDistribution(Protocol):
    """Start states and start times of training paths."""

    nx: int

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """``x0 (n, nx)`` and start times ``t0 (n,)`` (snapped to the training grid by the trainer)."""
        ...


class TaskDistribution(Protocol):
    """Task parameters ``c (n, p)`` of a conditioned network's training paths."""

    n_params: int

    def sample(self, n: int, generator: torch.Generator) -> Tensor: ...


def _box(name: str, low, high, dtype, device) -> tuple[Tensor, Tensor]:
    low = as_float(f"{name} low", low, dtype, device)
    high = as_float(f"{name} high", high, low.dtype, low.device)
    check_shape(f"{name} low", low, (None,))
    check_shape(f"{name} high", high, tuple(low.shape), " (as low)")
    check_finite(f"{name} low", low)
    check_finite(f"{name} high", high)
    if bool((high < low).any()):
        raise ValueError(f"{name}: high must be >= low in every coordinate, got low {low.tolist()} and high {high.tolist()}")
    return low, high


def _latest(latest) -> float:
    if not (latest >= 0 and math.isfinite(latest)):
        raise ValueError(f"latest must be finite and >= 0, got {latest}")
    return float(latest)


class BoxStarts(TensorHolder):
    """States uniform in the box ``[low, high]`` and times uniform in ``[0, latest]``.

    Args:
        low, high: ``(nx,)`` corners (equal entries fix a coordinate).
        latest: the latest start time (``0``: every path starts at ``t = 0``).
    """

    def __init__(self, low, high, latest: float = 0.0, *, dtype=None, device=None):
        self.low, self.high = _box("BoxStarts", low, high, dtype, device)
        self.nx = self.low.shape[0]
        self.latest = _latest(latest)

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        u = torch.rand((n, self.nx), generator=generator, dtype=self.low.dtype, device=self.low.device)
        t = torch.rand((n,), generator=generator, dtype=self.low.dtype, device=self.low.device) * self.latest
        return self.low + u * (self.high - self.low), t

    def description(self) -> dict:
        return {"kind": "BoxStarts", "low": self.low.cpu(), "high": self.high.cpu(), "latest": self.latest}


class GaussianStarts(TensorHolder):
    """States ``mean + std ⊙ N(0, I)`` and times uniform in ``[0, latest]``.

    Args:
        mean, std: ``(nx,)``; a zero ``std`` fixes a coordinate.
        latest: the latest start time.
    """

    def __init__(self, mean, std, latest: float = 0.0, *, dtype=None, device=None):
        self.mean = as_float("mean", mean, dtype, device)
        self.std = as_float("std", std, self.mean.dtype, self.mean.device)
        check_shape("mean", self.mean, (None,))
        check_shape("std", self.std, tuple(self.mean.shape), " (as mean)")
        check_finite("mean", self.mean)
        check_finite("std", self.std)
        if bool((self.std < 0).any()):
            raise ValueError(f"std must be >= 0, got {self.std.tolist()}")
        self.nx = self.mean.shape[0]
        self.latest = _latest(latest)

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        z = torch.randn((n, self.nx), generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        t = torch.rand((n,), generator=generator, dtype=self.mean.dtype, device=self.mean.device) * self.latest
        return self.mean + z * self.std, t

    def description(self) -> dict:
        return {"kind": "GaussianStarts", "mean": self.mean.cpu(), "std": self.std.cpu(), "latest": self.latest}


class MixedStarts:
    """Each path from one of several start distributions, chosen with the given probabilities."""

    def __init__(self, parts, weights=None):
        self.parts = list(parts)
        if not self.parts:
            raise ValueError("MixedStarts needs at least one start distribution")
        nx = {p.nx for p in self.parts}
        if len(nx) > 1:
            raise ValueError(f"the start distributions disagree on nx: {sorted(nx)}")
        self.nx = nx.pop()
        w = torch.ones(len(self.parts), dtype=torch.float64) if weights is None else torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (len(self.parts),) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or w.sum() <= 0:
            raise ValueError(f"weights must be {len(self.parts)} non-negative numbers with a positive sum, got {w.tolist()}")
        self.weights = w / w.sum()

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        draws = [p.sample(n, generator) for p in self.parts]
        x = torch.stack([d[0] for d in draws])  # (parts, n, nx)
        t = torch.stack([d[1] for d in draws])
        # On the draws' device, the generator's: a CUDA generator cannot draw from CPU weights.
        index = torch.multinomial(self.weights.to(x.device), n, replacement=True, generator=generator)
        rows = torch.arange(n, device=x.device)
        return x[index, rows], t[index, rows]

    def description(self) -> dict | None:
        parts = [describe(p) for p in self.parts]
        return None if None in parts else {"kind": "MixedStarts", "parts": parts, "weights": self.weights}


class BoxTasks(TensorHolder):
    """Task parameters uniform in ``[low, high]``, each draw repeated ``repeat`` times.

    E.g. one target ``(x, y)`` shared by ``M`` members: ``BoxTasks([30, 10], [40, 32], repeat=M)``
    gives parameters ``(n, 2M)``.
    """

    def __init__(self, low, high, repeat: int = 1, *, dtype=None, device=None):
        self.low, self.high = _box("BoxTasks", low, high, dtype, device)
        self.repeat = int(repeat)
        if self.repeat < 1:
            raise ValueError(f"repeat must be >= 1, got {repeat}")
        self.n_params = self.low.shape[0] * self.repeat

    def sample(self, n: int, generator: torch.Generator) -> Tensor:
        u = torch.rand((n, self.low.shape[0]), generator=generator, dtype=self.low.dtype, device=self.low.device)
        return (self.low + u * (self.high - self.low)).repeat(1, self.repeat)

    def description(self) -> dict:
        return {"kind": "BoxTasks", "low": self.low.cpu(), "high": self.high.cpu(), "repeat": self.repeat}


class TrajectoryStarts(TensorHolder):
    """States along reference trajectories (e.g. recorded runs of another controller), perturbed.

    A path starts at a uniformly chosen step ``n`` of a uniformly chosen trajectory, at time
    ``t_n``, from that state plus ``std ⊙ N(0, I)``.

    Args:
        states: ``(T+1, E, nx)`` ``E`` trajectories on the time grid ``times (T+1,)``; the last
            state (at the final time) is never a start.
        std: ``(nx,)`` perturbation s.d. (a number for every coordinate).
    """

    def __init__(self, states, times, std=0.0, *, dtype=None, device=None):
        self.states = as_float("states", states, dtype, device)
        check_shape("states", self.states, (None, None, None), " (T+1, E, nx)")
        check_finite("states", self.states)
        self.times = as_float("times", times, self.states.dtype, self.states.device)
        check_shape("times", self.times, (self.states.shape[0],), " (T+1,)")
        check_finite("times", self.times)
        if self.states.shape[0] < 2:
            raise ValueError("states must hold at least two steps (T+1 >= 2)")
        self.nx = self.states.shape[-1]
        self.std = as_float("std", std, self.states.dtype, self.states.device).expand(self.nx).clone()
        check_finite("std", self.std)
        if bool((self.std < 0).any()):
            raise ValueError(f"std must be >= 0, got {self.std.tolist()}")

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        steps, episodes = self.states.shape[0] - 1, self.states.shape[1]
        device = self.states.device
        step = torch.randint(0, steps, (n,), generator=generator, device=device)
        episode = torch.randint(0, episodes, (n,), generator=generator, device=device)
        z = torch.randn((n, self.nx), generator=generator, dtype=self.states.dtype, device=device)
        return self.states[step, episode] + z * self.std, self.times[step]

    def description(self) -> dict:
        return {"kind": "TrajectoryStarts", "states": self.states.cpu(), "times": self.times.cpu(), "std": self.std.cpu()}


def describe(distribution) -> dict | None:
    """What a start or task distribution draws from (its kind and parameters: tensors and numbers),
    which a checkpoint keeps so that a resume under another distribution is refused; ``None`` for
    a distribution that does not say (one of the user's own), or none."""
    describe_fn = getattr(distribution, "description", None)
    return None if describe_fn is None else describe_fn()


def description_difference(saved, ours, where: str = "") -> str | None:
    """Where two :func:`describe` results differ (``kind``, ``parts[1].low``, ...), or ``None``."""
    if isinstance(saved, dict) and isinstance(ours, dict):
        for key in sorted(set(saved) | set(ours)):
            path = f"{where}.{key}" if where else key
            found = path if key not in saved or key not in ours else description_difference(saved[key], ours[key], path)
            if found:
                return found
        return None
    if isinstance(saved, list | tuple) and isinstance(ours, list | tuple):
        if len(saved) != len(ours):
            return f"{where} (number of parts)"
        return next((found for i, (a, b) in enumerate(zip(saved, ours, strict=True))
                     if (found := description_difference(a, b, f"{where}[{i}]"))), None)
    if isinstance(saved, Tensor) or isinstance(ours, Tensor):
        same = isinstance(saved, Tensor) and isinstance(ours, Tensor) and saved.shape == ours.shape and bool(
            torch.equal(saved.to(ours.dtype), ours))
    else:
        same = saved == ours
    return None if same else where or "value"
