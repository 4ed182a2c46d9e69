"""Passive (uncontrolled) dynamics: per-agent row-stochastic matrices and their Kronecker product.

A factor ``(S_a, S_a)`` is stored as padded successor lists: ``successors (S_a, D_a)`` indices
and ``log_p (S_a, D_a)`` log-probabilities, ``-inf`` on padding. Every joint operation is then a
logsumexp gathered over each state's few successors, which is exact per state in log space (a
per-slice max in an exp-matmul-log product underflows: docs/math.md §1) and never builds
``(states × S_a)`` temporaries for sparse factors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .._validate import check_dtype, tolerance


class PassiveFactor:
    """One agent's passive transitions ``p(x'|x)`` as padded successor lists.

    Args:
        matrix: ``(S, S)`` row-stochastic tensor, dense or sparse (COO/CSR), float32/float64.
    """

    def __init__(self, matrix: Tensor):
        if not isinstance(matrix, Tensor):
            raise TypeError(f"a passive matrix must be a torch.Tensor, got {type(matrix).__name__}")
        check_dtype("P", matrix)
        if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.shape[0] == 0:
            raise ValueError(f"P must be a square (S, S) matrix with S >= 1 states, got shape {tuple(matrix.shape)}")
        dense = matrix.to_dense() if matrix.layout != torch.strided else matrix
        if not bool(torch.isfinite(dense).all()):
            raise ValueError("P has NaN or infinite entries")
        if bool((dense < 0).any()):
            r, c = (dense < 0).nonzero()[0].tolist()
            raise ValueError(f"P must be non-negative: P[{r}, {c}] = {dense[r, c].item():.3g}")
        sums = dense.sum(1)
        row_tol = tolerance("row_sum", dense.dtype)
        bad = ((sums - 1).abs() > row_tol).nonzero()
        if len(bad):
            r = bad[0].item()
            # Every digit the sum needs: at 6 a row off by 1e-7 (past float64's 1e-10) read "sums to 1".
            total = sums[r].item()
            raise ValueError(
                f"P must be row-stochastic: row {r} sums to {total!r} (off by {abs(total - 1):.3g}, more than "
                f"the {dense.dtype} tolerance {row_tol:g})"
            )
        self.n_states = dense.shape[0]
        self.dtype, self.device = dense.dtype, dense.device
        support = dense > 0
        self.max_successors = int(support.sum(1).max())
        # Stable sort puts each row's successors first, in increasing state order.
        order = torch.sort((~support).to(torch.int8), dim=1, stable=True).indices[:, : self.max_successors]
        self.log_p = dense.gather(1, order).log()
        # Padding points at state 0 with log-probability -inf, so gathers stay in range.
        self.successors = torch.where(torch.isfinite(self.log_p), order, order.new_zeros(()))

    @classmethod
    def from_lists(cls, successors: Tensor, log_p: Tensor) -> PassiveFactor:
        """Rebuild from padded lists ``successors, log_p (S, D)`` (as stored by ``io``)."""
        factor = object.__new__(cls)
        factor.successors, factor.log_p = successors, log_p
        factor.n_states, factor.max_successors = log_p.shape
        factor.dtype, factor.device = log_p.dtype, log_p.device
        return factor

    def dense(self) -> Tensor:
        """The ``(S, S)`` matrix (built once, then cached)."""
        cached = self.__dict__.get("_dense")
        if cached is None:
            cached = torch.zeros(self.n_states, self.n_states, dtype=self.dtype, device=self.device)
            cached.scatter_add_(1, self.successors, self.log_p.exp())
            self._dense = cached
        return cached

    def to(self, device=None, dtype=None) -> PassiveFactor:
        """A copy on another device and/or dtype."""
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        clone._dense = None
        clone.__dict__.pop("_support", None)  # the reachability support (_support.support_matrix): rebuilt on the new device
        clone.log_p = self.log_p.to(device=device, dtype=dtype)
        clone.successors = self.successors.to(device=clone.log_p.device)
        clone.dtype, clone.device = clone.log_p.dtype, clone.log_p.device
        return clone


class KroneckerPassive:
    """Joint passive operator ``p̄(x̄'|x̄) = Π_a p_a(x'_a|x_a)`` of a factorial subsystem.

    Never materialised: it is applied mode by mode. The joint state has shape ``(S_1..S_k)``.

    Args:
        factors: per-member row-stochastic ``(S_a, S_a)`` tensors (dense or sparse) or
            :class:`PassiveFactor` objects, all of one dtype and device.
    """

    def __init__(self, factors: Sequence[Tensor | PassiveFactor]):
        factors = [f if isinstance(f, PassiveFactor) else PassiveFactor(f) for f in factors]
        if not factors:
            raise ValueError("KroneckerPassive needs at least one factor")
        for a, f in enumerate(factors[1:], start=1):
            if (f.dtype, f.device) != (factors[0].dtype, factors[0].device):
                raise TypeError(
                    f"all factors must share dtype and device: factor 0 is {factors[0].dtype} on "
                    f"{factors[0].device}, factor {a} is {f.dtype} on {f.device}"
                )
        self.factors = tuple(factors)

    @property
    def state_shape(self) -> tuple[int, ...]:
        return tuple(f.n_states for f in self.factors)

    @property
    def n_states(self) -> int:
        return math.prod(self.state_shape)

    @property
    def dtype(self) -> torch.dtype:
        return self.factors[0].dtype

    @property
    def device(self) -> torch.device:
        return self.factors[0].device

    def to(self, device=None, dtype=None) -> KroneckerPassive:
        """A copy on another device and/or dtype."""
        return KroneckerPassive([f.to(device=device, dtype=dtype) for f in self.factors])

    def dense(self) -> Tensor:
        """The materialised ``(n, n)`` joint matrix (small problems and tests only)."""
        out = self.factors[0].dense()
        for f in self.factors[1:]:
            out = torch.kron(out, f.dense())
        return out

    def __repr__(self) -> str:
        return f"KroneckerPassive(state_shape={self.state_shape}, successors={[f.max_successors for f in self.factors]})"


def as_passive(P) -> KroneckerPassive:
    """Wrap a single ``(S, S)`` matrix as a one-factor operator; pass operators through."""
    if isinstance(P, KroneckerPassive):
        return P
    if isinstance(P, PassiveFactor):
        return KroneckerPassive([P])
    if isinstance(P, Tensor):
        return KroneckerPassive([P])
    raise TypeError(f"P must be an (S, S) tensor or a KroneckerPassive, got {type(P).__name__}")
