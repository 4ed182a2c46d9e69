"""The result type shared by every desirability estimator: sampled, recorded or (later) learned.

Shapes: ``F`` tasks, ``B`` any batch of states, ``K`` rollouts, ``T`` steps, ``nu`` control dim. The task
axis comes first, then time (where there is one), then the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import torch
from torch import Tensor


@dataclass(frozen=True)
class DesirabilityEstimate:
    """``log Z^f(x̄, t)`` and the optimal control ``u^f(x̄, t)`` of ``F`` tasks at ``*B`` states.

    Attributes:
        log_z: ``(F, *B)``.
        control: ``(F, *B, nu)`` control to apply now.
        ess: ``(F, *B)`` effective sample size, or ``None`` for estimators that do not sample.
        control_sequence: ``(F, T, *B, nu)`` the whole open-loop plan (warm start; time after the
            task axis, as in rollouts and trajectories), or ``None``.
        log_sample_weights: ``(F, *B, K)`` normalised log importance weights, or ``None``.
    """

    log_z: Tensor
    control: Tensor
    ess: Tensor | None = None
    control_sequence: Tensor | None = None
    log_sample_weights: Tensor | None = None

    @property
    def n_tasks(self) -> int:
        return self.log_z.shape[0]

    def task(self, f: int) -> DesirabilityEstimate:
        """Task ``f`` alone (``-F <= f < F``, negative from the end), keeping a leading task dimension of size 1."""
        n = self.n_tasks
        if not -n <= f < n:
            raise IndexError(f"task {f} is out of range for an estimate of F = {n} tasks")
        f = f % n  # slice(-1, 0) would be empty
        pick = slice(f, f + 1)
        return DesirabilityEstimate(*(None if v is None else v[pick] for v in (
            self.log_z, self.control, self.ess, self.control_sequence, self.log_sample_weights)))

    def detach(self) -> DesirabilityEstimate:
        return replace(self, **{k: v.detach() for k, v in vars(self).items() if v is not None})


class DesirabilityModel(Protocol):
    """Anything that gives ``F`` tasks' desirability and control at states and a time.

    :class:`~torch_lsoc.continuous._path_integral.PathIntegralEstimator` samples it,
    :class:`~torch_lsoc.continuous._recording.RecordedDesirability` replays it, and a learned
    ``log_z_θ(x̄, t)`` wrapped in :class:`~torch_lsoc.continuous._gradient.GradientDesirability`
    (``u = σσᵀBᵀ∇ log_z_θ``) can stand in for either.
    """

    n_tasks: int
    nu: int

    def estimate(self, x: Tensor, t: float) -> DesirabilityEstimate:
        """``x (*B, nx)`` at time ``t`` -> estimate with ``log_z (F, *B)``, ``control (F, *B, nu)``."""
        ...


def effective_sample_size(log_weights: Tensor, dim: int = -1) -> Tensor:
    """``ESS = (Σ w)² / Σ w² = exp(2·lse(l) − lse(2l))`` of unnormalised log weights ``l``, in log space;
    0 where every weight is 0 (``l = -inf``: no sample counts), as
    :func:`~torch_lsoc.continuous._path_integral.path_integral_estimate` reports it."""
    total = torch.logsumexp(log_weights, dim)
    return torch.where(torch.isneginf(total), 0.0, torch.exp(2 * total - torch.logsumexp(2 * log_weights, dim)))
