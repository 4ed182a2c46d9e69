"""Save solved components with their problem, atomically, and load them back to compose later."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from .._atomic import write_atomic
from .passive import KroneckerPassive, PassiveFactor
from .problem import FirstExitProblem

FORMAT = "torch_lsoc.components/1"


@dataclass
class SolvedComponents:
    """``log_z (F, S_1..S_k)`` of ``F`` component tasks, their problem and free-form metadata
    (JSON-like: targets, names, config)."""

    problem: FirstExitProblem
    log_z: Tensor
    metadata: dict = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> Path:
        """Write to ``path`` atomically (a temporary file in the same folder, then a rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        p = self.problem
        payload = {
            "format": FORMAT,
            "factors": [{"successors": f.successors.cpu(), "log_p": f.log_p.cpu()} for f in p.passive.factors],
            "q": p.q.cpu(),
            "boundary": p.boundary.cpu(),
            "log_z_boundary": p.log_z_boundary.cpu(),
            "lam": p.lam,
            "log_z": self.log_z.cpu(),
            "metadata": self.metadata,
        }
        write_atomic(path, lambda f: torch.save(payload, f))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None) -> SolvedComponents:
        """Load what :meth:`save` wrote (tensors only: safe ``weights_only`` unpickling)."""
        payload = torch.load(path, map_location=map_location, weights_only=True)
        if payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not a torch_lsoc components file (format {payload.get('format')!r})")
        factors = [PassiveFactor.from_lists(f["successors"], f["log_p"]) for f in payload["factors"]]
        problem = FirstExitProblem(
            KroneckerPassive(factors), payload["q"], payload["boundary"], payload["log_z_boundary"], payload["lam"]
        )
        return cls(problem, payload["log_z"], payload["metadata"])
