"""A multilayer perceptron that returns its outputs and their input gradient in one pass.

The learned value needs ``∇_x V_θ`` at every training point, and the training loss is built on
it (so its parameter gradient is a second derivative). Writing the input gradient of the trunk
out by hand (the chain rule through every layer, for all ``F`` outputs at once) costs about one
extra forward pass per output, needs no ``create_graph`` double backward, and lets rollouts ask
for controls without any autograd at all. Shapes: ``P`` points, ``d`` inputs, ``F`` outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

ACTIVATIONS = ("silu", "tanh", "softplus")


def activation_and_slope(name: str, a: Tensor) -> tuple[Tensor, Tensor]:
    """``(act(a), act'(a))`` of a named activation."""
    if name == "silu":
        s = torch.sigmoid(a)
        return a * s, s * (1 + a * (1 - s))
    if name == "tanh":
        h = torch.tanh(a)
        return h, 1 - h * h
    return nn.functional.softplus(a), torch.sigmoid(a)


class GradientMLP(nn.Module):
    """``depth`` hidden layers of ``width`` units and a linear head of ``F`` outputs.

    Args:
        d_in: inputs ``d``; n_out: outputs ``F``; width, depth: the trunk; activation: one of
            :data:`ACTIVATIONS` (smooth: the loss differentiates the input gradient again).
        grad_inputs: how many leading inputs the gradient is taken for (all by default).
    """

    def __init__(self, d_in: int, n_out: int, *, width: int = 128, depth: int = 2, activation: str = "silu",
                 grad_inputs: int | None = None, dtype=None, device=None):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
        if width < 1 or depth < 1:
            raise ValueError(f"width and depth must be >= 1, got width={width}, depth={depth}")
        sizes = [d_in] + [width] * depth
        self.hidden = nn.ModuleList(nn.Linear(a, b, dtype=dtype, device=device) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.head = nn.Linear(width, n_out, dtype=dtype, device=device)
        self.activation = activation
        self.grad_inputs = d_in if grad_inputs is None else int(grad_inputs)

    def forward(self, z: Tensor) -> Tensor:
        """``(P, d) -> (P, F)``."""
        for layer in self.hidden:
            z = activation_and_slope(self.activation, layer(z))[0]
        return self.head(z)

    def forward_and_input_grad(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``(P, d) -> (P, F), (P, F, grad_inputs)``: the outputs and ``∂out_f/∂z_i``."""
        slopes = []
        for layer in self.hidden:
            z, slope = activation_and_slope(self.activation, layer(z))
            slopes.append(slope)
        out = self.head(z)
        # Reverse-mode by hand, all F outputs at once: g = ∂out/∂(layer output), (P, F, width).
        g = self.head.weight.unsqueeze(0)
        for i in range(len(self.hidden) - 1, 0, -1):
            g = (g * slopes[i].unsqueeze(1)) @ self.hidden[i].weight
        first = self.hidden[0].weight[:, : self.grad_inputs]
        return out, (g * slopes[0].unsqueeze(1)) @ first
