"""A multilayer perceptron that returns its outputs and their input gradient in one pass.

The learned value needs ``∇_x V_θ`` at every training point, and the training loss is built on
it (so its parameter gradient is a second derivative). Writing the input gradient of the trunk
out by hand (the chain rule through every layer, for all ``F`` outputs at once) costs about one
extra forward pass per output, needs no ``create_graph`` double backward, and lets rollouts ask
for controls without any autograd at all. Shapes: ``P`` points, ``d`` inputs, ``F`` outputs.
"""

from __future__ import annotations

import torch
import torch.autograd.forward_ad as fwad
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


def activation_curvature(name: str, a: Tensor, act: Tensor, slope: Tensor) -> Tensor:
    """``act''(a)`` from :func:`activation_and_slope`'s ``act(a)`` and ``act'(a)``."""
    if name == "silu":  # s(1 − s)(2 + a(1 − 2s)) with s = σ(a)
        s = torch.sigmoid(a)
        return s * (_ONE - s) * (2 * _ONE + a * (_ONE - 2 * s))
    if name == "tanh":
        return -2 * act * slope
    return slope * (_ONE - slope)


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
def mlp_forward(layers: list[tuple[Tensor, Tensor]], activation: str, z: Tensor, heads: Tensor | None = None) -> Tensor:
    """An MLP given as ``(weight, bias)`` per layer (the last one linear): ``(P, d) -> (P, F)``
    (with ``heads (P,)``: ``(P, 1)``, output ``heads_p`` at point ``p``, see :func:`mlp_forward_and_input_grad`)."""
    for weight, bias in layers[:-1]:
        z = activation_and_slope(activation, linear(z, weight, bias))[0]
    return _head(layers[-1], z, heads)[0]


def _head(layer: tuple[Tensor, Tensor], z: Tensor, heads: Tensor | None) -> tuple[Tensor, Tensor]:
    """The linear head on the last hidden layer ``z (P, width)``: the outputs and ``∂out/∂z`` as
    ``(1, F, width)`` for every output or, with ``heads``, ``(P, 1, width)`` for each point's own."""
    weight, bias = layer
    if heads is None:
        return linear(z, weight, bias), weight.unsqueeze(0)
    chosen = weight[heads]  # (P, width)
    return (z * chosen).sum(-1, keepdim=True) + bias[heads].unsqueeze(-1), chosen.unsqueeze(1)


def _silu_and_slope_fused(a: Tensor) -> tuple[Tensor, Tensor]:
    """``silu(a)`` and its slope ``s + silu(a)(1 − s)``: one operation fewer than :func:`activation_and_slope`,
    the same to rounding (not used in training, whose results are kept bitwise)."""
    s = torch.sigmoid(a)
    out = a * s
    return out, torch.addcmul(s, out, _ONE - s)


def mlp_forward_and_input_grad(layers: list[tuple[Tensor, Tensor]], activation: str, z: Tensor, grad_inputs: int,
                               fused_slope: bool = False, heads: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`mlp_forward` and ``∂out_f/∂z_i`` for the first ``grad_inputs`` inputs: ``(P, F), (P, F, grad_inputs)``
    (``fused_slope``: SiLU's slope in fewer operations, for a control step).

    With ``heads (P,)`` (long), point ``p`` gets output ``heads_p`` only: ``(P, 1), (P, 1, grad_inputs)``.
    Where each point follows one task (a rollout, or a loss taken on each path's own task) this
    is the same numbers as picking them from all ``F`` (to rounding), and the back-propagated
    ``∂out/∂(layer output)`` is ``F`` times smaller: at ``P`` in the thousands that product is
    most of the pass.

    A dual ``z`` (forward-mode AD) outside grad mode, as in a Hessian-vector product, takes
    :class:`_ForwardTangents`: the same values, and tangents from a hand-written rule (measured at
    about two thirds of the time forward mode takes through the operations one by one).
    """
    if heads is None and not torch.is_grad_enabled() and fwad.unpack_dual(z).tangent is not None:
        return _ForwardTangents.apply(z, activation, grad_inputs, *(w for layer in layers for w in layer))
    return _forward_and_input_grad(layers, activation, z, grad_inputs, fused_slope, heads=heads)[:2]


def _forward_and_input_grad(layers, activation: str, z: Tensor, grad_inputs: int, fused_slope: bool = False, keep: bool = False,
                            heads: Tensor | None = None):
    """:func:`mlp_forward_and_input_grad`'s values and, with ``keep``, per hidden layer its pre-activation,
    activation, slope and the back-propagated ``∂out/∂(layer output)`` (what the tangent rule reuses;
    without ``keep`` nothing outlives its layer that the values do not need)."""
    pre, acts, slopes = [], [], []
    for weight, bias in layers[:-1]:
        a = linear(z, weight, bias)
        z, slope = _silu_and_slope_fused(a) if fused_slope and activation == "silu" else activation_and_slope(activation, a)
        if keep:
            pre.append(a)
            acts.append(z)
        slopes.append(slope)
    # Reverse-mode by hand, all F outputs (or each point's own) at once: g = ∂out/∂(layer output), (P, F, width).
    out, g = _head(layers[-1], z, heads)
    back = [g]
    for i in range(len(slopes) - 1, 0, -1):
        g = (g * slopes[i].unsqueeze(1)) @ layers[i][0]
        if keep:
            back.append(g)
    grad = (g * slopes[0].unsqueeze(1)) @ layers[0][0][:, :grad_inputs]
    return out, grad, (pre, acts, slopes, back[::-1]) if keep else None


class _ForwardTangents(torch.autograd.Function):
    """:func:`mlp_forward_and_input_grad` with a hand-written forward-mode rule (no backward: used
    outside grad mode only). With ``a_k``, ``s_k = act'(a_k)`` and ``g_k`` the layers'
    pre-activations, slopes and back-propagated gradients, a tangent ``ż`` gives
    ``ȧ_1 = W_1ż``, ``ȧ_{k+1} = W_{k+1}(s_k ȧ_k)``, ``ȯut = W_o(s_L ȧ_L)`` forwards and
    ``ė_k = ġ_k s_k + g_k act''(a_k) ȧ_k``, ``ġ_{k−1} = ė_k W_k`` backwards (``ġ_L = 0``), the
    gradient's tangent ``ė_1 W_1``: two products per layer, against forward mode's one per
    operation of the reverse pass."""

    @staticmethod
    def forward(ctx, z, activation, grad_inputs, *flat):
        layers = list(zip(flat[::2], flat[1::2], strict=True))
        out, grad, (pre, acts, slopes, back) = _forward_and_input_grad(layers, activation, z, grad_inputs, keep=True)
        ctx.activation, ctx.grad_inputs, ctx.depth = activation, grad_inputs, len(pre)
        ctx.set_materialize_grads(False)  # the weights' tangents arrive as None, not as zeros
        ctx.save_for_forward(*flat, *pre, *acts, *slopes, *back)
        return out, grad

    @staticmethod
    def jvp(ctx, z_dot, _activation, _grad_inputs, *flat_dots):
        if any(d is not None for d in flat_dots):
            raise NotImplementedError("the hand-written tangent rule differentiates along the input only, not the weights")
        saved, L = ctx.saved_tensors, ctx.depth
        n_flat = len(saved) - 4 * L
        weights = saved[:n_flat:2]
        pre, acts, slopes, back = (saved[n_flat + i * L:n_flat + (i + 1) * L] for i in range(4))
        a_dot, curvature_dots = z_dot @ weights[0].T, []
        for k in range(L):
            curvature_dots.append(activation_curvature(ctx.activation, pre[k], acts[k], slopes[k]) * a_dot)
            a_dot = (slopes[k] * a_dot) @ weights[k + 1].T
        out_dot = a_dot
        g_dot = None
        for k in range(L - 1, -1, -1):
            e_dot = back[k] * curvature_dots[k].unsqueeze(1)
            if g_dot is not None:
                e_dot = e_dot + g_dot * slopes[k].unsqueeze(1)
            g_dot = e_dot @ (weights[k][:, : ctx.grad_inputs] if k == 0 else weights[k])
        return out_dot, g_dot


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
