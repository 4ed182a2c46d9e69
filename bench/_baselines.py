"""Classic solvers that bench/discrete.py times against: they work on the materialised joint matrix.

Both work in linear space on the scaled system of docs/math.md §1, one task at a time, in numpy/scipy
(scipy's sparse matvec and SuperLU run on one thread whatever torch's thread count).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from torch_lsoc.discrete import KroneckerPassive


def materialise(passive: KroneckerPassive) -> sp.csr_matrix:
    """The ``(n, n)`` joint matrix ``P_1 ⊗ … ⊗ P_k`` as scipy CSR (row-major joint index)."""
    out = sp.csr_matrix(np.asarray(passive.factors[0].dense().cpu()))
    for factor in passive.factors[1:]:
        out = sp.kron(out, sp.csr_matrix(np.asarray(factor.dense().cpu())), format="csr")
    return out


def materialised_bytes(passive: KroneckerPassive) -> int:
    """Bytes of the CSR joint matrix: ``nnz × (8 value + 8 index) + 8 (n + 1)`` indptr.

    ``nnz = Π_a nnz(P_a)`` (= ``n × Π_a`` mean successors per state).
    """
    nnz = math.prod(int(np.count_nonzero(np.asarray(f.dense().cpu()))) for f in passive.factors)
    return nnz * 16 + 8 * (passive.n_states + 1)


class ScaledSystem:
    """The pieces of ``z_I = D (P_II z_I + P_IB z_B)``, ``D = diag(e^{-q_I/λ})``, built once.

    Args:
        matrix: ``(n, n)`` CSR joint matrix; ``q``, ``boundary``: flat ``(n,)`` numpy arrays.
    """

    def __init__(self, matrix: sp.csr_matrix, q: np.ndarray, boundary: np.ndarray, lam: float):
        self.interior = np.flatnonzero(~boundary)
        self.boundary = np.flatnonzero(boundary)
        rows = matrix[self.interior]
        self.p_ii = rows[:, self.interior].tocsr()
        self.p_ib = rows[:, self.boundary].tocsr()
        self.d = np.exp(-q[self.interior] / lam)
        self.lam, self.n = lam, matrix.shape[0]

    def rhs(self, h: np.ndarray) -> np.ndarray:
        """``D P_IB z_B`` for a flat ``(n,)`` final cost ``h``."""
        return self.d * (self.p_ib @ np.exp(-h[self.boundary] / self.lam))

    def log_z(self, z_interior: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Flat ``(n,)`` ``log Z`` (``-inf`` where Z underflowed to 0)."""
        out = np.empty(self.n)
        with np.errstate(divide="ignore"):
            out[self.interior] = np.log(z_interior)
        out[self.boundary] = -h[self.boundary] / self.lam
        return out


def z_iteration(system: ScaledSystem, h: np.ndarray, tol: float = 1e-10, max_iter: int = 100_000):
    """The paper's Z-iteration from ``z_I = 0``; stops when every state with ``Z > 0`` changes by
    less than ``tol`` in log (a state that just turned positive counts as changed).

    Returns ``(log_z (n,), iterations)``.
    """
    b = system.rhs(h)
    z = np.zeros_like(b)
    for it in range(1, max_iter + 1):
        new = system.d * (system.p_ii @ z) + b
        positive = new > 0
        old = z[positive]
        change = np.abs(np.log(new[positive] / old)) if old.all() else np.inf
        z = new
        if np.max(change, initial=0.0) < tol:
            return system.log_z(z, h), it
    return system.log_z(z, h), max_iter


def direct_solve(system: ScaledSystem, h: np.ndarray, permc_spec: str = "NATURAL") -> np.ndarray:
    """Sparse LU (SuperLU) of ``(I - D P_II) z_I = D P_IB z_B``; flat ``log_z (n,)``.

    The default column order is the joint index's own (a band of width ≈ S^(k-1)): on the paper's
    3-agent subsystem it factorised in 137 s against 253 s for MMD_AT_PLUS_A and > 12 min for
    COLAMD (``spsolve``'s default), all measured on this 2-core machine under load.
    """
    a = (sp.identity(len(system.interior), format="csc") - sp.diags(system.d) @ system.p_ii).tocsc()
    return system.log_z(spla.splu(a, permc_spec=permc_spec).solve(system.rhs(h)), h)
