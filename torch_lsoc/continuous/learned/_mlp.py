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
from torch.nn.functional import linear

ACTIVATIONS = ("silu", "tanh", "softplus")

# A 0-dim tensor instead of the number 1: the same values in any dtype and on any device (it takes
# the other operand's), without wrapping a Python scalar on every call (at a control step's small
# batches that wrapping costs as much as the arithmetic).
_ONE = torch.ones((), dtype=torch.float64)


def activation_and_slope(name: str, a: Tensor) -> tuple[Tensor, Tensor]:
    """``(act(a), act'(a))`` of a named activation."""
    if name == "silu":
        s = torch.sigmoid(a)
        return a * s, s * (_ONE + a * (_ONE - s))
    if name == "tanh":
        h = torch.tanh(a)
        return h, _ONE - h * h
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

    @property
    def layers(self) -> list[tuple[Tensor, Tensor]]:
        """``(weight, bias)`` of every hidden layer, then the head's."""
        return [(layer.weight, layer.bias) for layer in (*self.hidden, self.head)]

    def forward(self, z: Tensor) -> Tensor:
        """``(P, d) -> (P, F)``."""
        return mlp_forward(self.layers, self.activation, z)

    def forward_and_input_grad(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``(P, d) -> (P, F), (P, F, grad_inputs)``: the outputs and ``∂out_f/∂z_i``."""
        return mlp_forward_and_input_grad(self.layers, self.activation, z, self.grad_inputs)


# The layers are applied as functions, not called as modules: at a control step's batch the module
# call's hook machinery costs about as much as the product.
def mlp_forward(layers: list[tuple[Tensor, Tensor]], activation: str, z: Tensor) -> Tensor:
    """An MLP given as ``(weight, bias)`` per layer (the last one linear): ``(P, d) -> (P, F)``."""
    for weight, bias in layers[:-1]:
        z = activation_and_slope(activation, linear(z, weight, bias))[0]
    return linear(z, *layers[-1])


def _silu_and_slope_fused(a: Tensor) -> tuple[Tensor, Tensor]:
    """``silu(a)`` and its slope ``s + silu(a)(1 − s)``: one operation fewer than :func:`activation_and_slope`,
    the same to rounding (not used in training, whose results are kept bitwise)."""
    s = torch.sigmoid(a)
    out = a * s
    return out, torch.addcmul(s, out, _ONE - s)


def mlp_forward_and_input_grad(layers: list[tuple[Tensor, Tensor]], activation: str, z: Tensor, grad_inputs: int,
                               fused_slope: bool = False) -> tuple[Tensor, Tensor]:
    """:func:`mlp_forward` and ``∂out_f/∂z_i`` for the first ``grad_inputs`` inputs: ``(P, F), (P, F, grad_inputs)``
    (``fused_slope``: SiLU's slope in fewer operations, for a control step)."""
    slopes = []
    for weight, bias in layers[:-1]:
        a = linear(z, weight, bias)
        z, slope = _silu_and_slope_fused(a) if fused_slope and activation == "silu" else activation_and_slope(activation, a)
        slopes.append(slope)
    out = linear(z, *layers[-1])
    # Reverse-mode by hand, all F outputs at once: g = ∂out/∂(layer output), (P, F, width).
    g = layers[-1][0].unsqueeze(0)
    for i in range(len(slopes) - 1, 0, -1):
        g = (g * slopes[i].unsqueeze(1)) @ layers[i][0]
    return out, (g * slopes[0].unsqueeze(1)) @ layers[0][0][:, :grad_inputs]


def summed_layers(first: GradientMLP, second: GradientMLP, columns: Tensor, first_scale: float) -> list[tuple[Tensor, Tensor]]:
    """One MLP, twice as wide, that computes ``first_scale · first(z) + second(z[..., columns])``.

    The hidden layers are stacked (block-diagonal after the first, whose second block reads only
    ``columns`` of the input) and the heads added. It gives the same function as the two networks
    run apart, to rounding, in half as many tensor operations: what costs at small batches.
    """
    layers = []
    for i, (a, b) in enumerate(zip(first.layers[:-1], second.layers[:-1], strict=True)):
        if i == 0:
            reads = a[0].new_zeros(b[0].shape[0], a[0].shape[1]).index_copy_(1, columns, b[0])
            weight = torch.cat((a[0], reads))
        else:
            weight = torch.block_diag(a[0], b[0])
        layers.append((weight, torch.cat((a[1], b[1]))))
    (head_a, bias_a), (head_b, bias_b) = first.layers[-1], second.layers[-1]
    layers.append((torch.cat((first_scale * head_a, head_b), dim=1), first_scale * bias_a + bias_b))
    return layers
