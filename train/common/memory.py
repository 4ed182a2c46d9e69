"""Will it fit? The memory a run will need, checked against what the machine has, before any work."""

from __future__ import annotations

from pathlib import Path

import torch

from .config import ConfigError


def available_bytes(device: torch.device) -> int | None:
    """Free memory of ``device`` now (CUDA: the device's; CPU: ``MemAvailable``); None if unknown."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def format_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    raise AssertionError("the loop returns at PB")


def check_fits(key: str, need: int, what: str, fix: str, device: torch.device) -> None:
    """Raise :class:`ConfigError` naming ``key`` when ``need`` bytes (a lower bound, described by
    ``what``) exceed the free memory of ``device``."""
    have = available_bytes(device)
    if have is not None and need > have:
        raise ConfigError(
            f"{key}: {what} need at least {format_bytes(need)}, and {device} has {format_bytes(have)} free; {fix}"
        )
