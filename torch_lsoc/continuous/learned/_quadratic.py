"""A learned quadratic form in the network's inputs whose coefficients are polynomials in time.

``Q^f(u, t̂) = Σ_k T_k(t̂) [½ uᵀ S_k^f u + l_k^fᵀ u + m_k^f]`` with ``T_k`` the Chebyshev polynomials
(``k = 0 … degree``) of the normalised time ``t̂ ∈ [−1, 1]``. Linear-quadratic problems have a value
``½ xᵀP(t)x + c(t)``, and problems near a target are close to one: an MLP represents a quadratic
form in ``d`` inputs only approximately (the harder the larger ``d``), this term exactly at each time
(its time dependence up to the polynomial fit), and the MLP beside it learns what is not quadratic.
Shapes: ``P`` points, ``d`` inputs, ``F`` outputs, ``K`` basis functions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def chebyshev_basis(t_hat: Tensor, n: int) -> Tensor:
    """``T_0 … T_{n−1}`` at ``t_hat (*)``: ``(*, n)``."""
    columns = [torch.ones_like(t_hat), t_hat][:n]
    while len(columns) < n:
        columns.append(2 * t_hat * columns[-1] - columns[-2])
    return torch.stack(columns, -1)


class TimeQuadratic(nn.Module):
    """``Q^f(u, t̂)`` of ``F`` outputs in ``d`` inputs; zero at initialisation.

    The stored matrices are scaled, ``S_k = (M_k + M_kᵀ)/(2√d)``. Adam moves every entry by about its
    learning rate ``η``: a step of independent signs then changes ``½uᵀS_k u`` by about ``η‖u‖²/√d ≈ η√d``
    on normalised inputs (``‖u‖² ≈ d``), as it changes ``l_kᵀu`` and the output of an MLP head of ``d``
    units; unscaled, the ``d²`` entries of ``M_k`` would move the form ``√d`` times faster than the rest.

    Args:
        d: inputs; n_out: outputs ``F``; degree: of the time polynomials (``degree + 1`` basis functions);
        grad_inputs: how many leading inputs the gradient is taken for.
    """

    def __init__(self, d: int, n_out: int, degree: int, grad_inputs: int, *, dtype=None, device=None):
        super().__init__()
        if isinstance(degree, bool) or not isinstance(degree, int) or degree < 0:
            raise ValueError(f"quadratic_degree must be an integer >= 0 (or None: no quadratic term), got {degree!r}")
        self.d, self.n_out, self.n_basis, self.grad_inputs = int(d), int(n_out), degree + 1, int(grad_inputs)
        kw = {"dtype": dtype, "device": device}
        self.matrix = nn.Parameter(torch.zeros(n_out, self.n_basis, d, d, **kw))
        self.linear = nn.Parameter(torch.zeros(n_out, self.n_basis, d, **kw))
        self.constant = nn.Parameter(torch.zeros(n_out, self.n_basis, **kw))

    def coefficients(self) -> tuple[Tensor, Tensor, Tensor]:
        """``S (F, K, d, d)`` (symmetric), ``l (F, K, d)``, ``m (F, K)``."""
        m = self.matrix
        return (m + m.transpose(-1, -2)) / (2 * math.sqrt(self.d)), self.linear, self.constant

    def forward_and_input_grad(self, u: Tensor, t_hat: Tensor) -> tuple[Tensor, Tensor]:
        """``u (P, d)``, ``t_hat (P,)`` -> ``Q (P, F)``, ``∂Q/∂u_i (P, F, grad_inputs)``."""
        S, lin_k, m = self.coefficients()
        F, K, d, P = self.n_out, self.n_basis, self.d, u.shape[0]
        phi = chebyshev_basis(t_hat, K)  # (P, K)
        # One matmul for all K forms and F outputs: (φ ⊗ u) (P, K·d) against S read as (K·d, F·d).
        s_u = ((phi.unsqueeze(-1) * u.unsqueeze(1)).reshape(P, K * d) @ S.permute(1, 3, 0, 2).reshape(K * d, F * d)).reshape(P, F, d)
        lin = (phi @ lin_k.transpose(0, 1).reshape(K, F * d)).reshape(P, F, d)
        value = ((0.5 * s_u + lin) * u.unsqueeze(1)).sum(-1) + phi @ m.T
        return value, (s_u + lin)[..., : self.grad_inputs]

    def at_time(self, t_hat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The form at one time ``t_hat ()``: ``A (F, d, d)``, ``b (F, d)``, ``c (F,)`` with ``Q = ½uᵀAu + bᵀu + c``."""
        S, lin_k, m = self.coefficients()
        phi = chebyshev_basis(t_hat, self.n_basis)
        return torch.einsum("k,fkij->fij", phi, S), torch.einsum("k,fki->fi", phi, lin_k), m @ phi

    @torch.no_grad()
    def change_inputs(self, scale: Tensor, shift: Tensor, factor: Tensor | float = 1.0) -> None:
        """Keep ``factor · Q`` a function of new inputs ``u'`` with ``u = scale ⊙ u' + shift`` (``(d,)`` each)."""
        S, lin_k, _ = self.coefficients()
        s_shift = S @ shift  # (F, K, d)
        self.constant.add_(0.5 * (s_shift * shift).sum(-1) + lin_k @ shift).mul_(factor)
        self.linear.copy_(scale * (s_shift + lin_k) * factor)
        self.matrix.mul_(scale.unsqueeze(-1) * scale * factor)
