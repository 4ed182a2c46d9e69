"""Expectations under desirability policies ``u(x̄'|x̄) ∝ p̄(x̄'|x̄) exp(φ(x̄'))``, in log space.

Every policy this library produces has that form (optimal, composite, basis): ``φ`` is a
(possibly composite) ``log_z``. ``E_u[g](x̄) = Σ_± ±exp(log G[e^φ g_±](x̄) - log G[e^φ](x̄))``
with ``g = g_+ - g_-``: each part is a positive mode product, exact per state in log space.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .operator import log_passive_apply
from .passive import KroneckerPassive


def log_gain(log_z: Tensor, passive: KroneckerPassive) -> Tensor:
    """``log G[Z](x̄) = log Σ_x̄' p̄(x̄'|x̄) Z(x̄')``: ``(*B, S_1..S_k) -> (*B, S_1..S_k)``."""
    return log_passive_apply(log_z, passive)


def policy_expectation(potential: Tensor, passive: KroneckerPassive):
    """``g ↦ E_u[g]`` for ``u ∝ p̄ exp(potential)``; ``potential, g: (F, S_1..S_k)``.

    Where a successor has ``u = 0`` (``potential = -inf``) ``g`` is not read there.
    """
    normaliser = log_gain(potential, passive)
    neg_inf = potential.new_full((), -math.inf)
    reachable = torch.isfinite(potential)

    def expect(g: Tensor) -> Tensor:
        g = torch.where(reachable, g, 0)
        log_abs = g.abs().log()
        parts = torch.stack([torch.where(g > 0, potential + log_abs, neg_inf), torch.where(g < 0, potential + log_abs, neg_inf)])
        mapped = (log_passive_apply(parts, passive) - normaliser).exp()
        return torch.nan_to_num(mapped[0] - mapped[1], nan=0.0)

    return expect, normaliser
