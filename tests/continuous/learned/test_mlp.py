"""GradientMLP: the hand-written input gradient equals autograd's, and is differentiable in the weights."""

import pytest
import torch

from torch_lsoc.continuous.learned import ACTIVATIONS, GradientMLP
from torch_lsoc.continuous.learned._mlp import mlp_forward_and_input_grad, summed_layers

F64 = torch.float64
# torch scripts its forward-mode decompositions on first use, with a deprecated API: about torch, not this code.
JIT_WARNING = "ignore:`torch.jit.script` is deprecated:DeprecationWarning"


@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("depth", [1, 3])
def test_input_gradient_equals_autograd(activation, depth):
    torch.manual_seed(0)
    mlp = GradientMLP(5, 3, width=16, depth=depth, activation=activation, grad_inputs=4, dtype=F64)
    z = torch.randn(7, 5, dtype=F64, requires_grad=True)
    out, grad = mlp.forward_and_input_grad(z)
    torch.testing.assert_close(out, mlp(z), rtol=0, atol=0)
    expected = torch.stack([torch.autograd.grad(mlp(z)[:, f].sum(), z)[0][:, :4] for f in range(3)], dim=1)
    assert grad.shape == (7, 3, 4)
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-13)  # round-off of two orderings of one chain rule


class InputGradient(torch.nn.Module):
    """``forward`` = the MLP's input gradient, so ``torch.func.functional_call`` can swap a weight."""

    def __init__(self, mlp):
        super().__init__()
        self.mlp = mlp

    def forward(self, z):
        return self.mlp.forward_and_input_grad(z)[1]


def test_input_gradient_is_differentiable_in_the_weights():
    """The loss differentiates ∇_x V_θ again, in θ: gradcheck the hand-written chain rule in float64."""
    torch.manual_seed(1)
    wrapped = InputGradient(GradientMLP(3, 2, width=6, depth=2, dtype=F64))
    z = torch.randn(4, 3, dtype=F64)
    params = dict(wrapped.named_parameters())

    def input_grad(weight):
        return torch.func.functional_call(wrapped, {**params, "mlp.hidden.1.weight": weight}, (z,))

    weight = params["mlp.hidden.1.weight"].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(input_grad, (weight,))
    assert torch.autograd.gradgradcheck(input_grad, (weight,))


@pytest.mark.parametrize("depth", [1, 3])
def test_two_mlps_summed_into_one_give_their_scaled_sum_and_its_gradient(depth):
    torch.manual_seed(2)
    first = GradientMLP(5, 3, width=8, depth=depth, grad_inputs=4, dtype=F64)
    second = GradientMLP(3, 3, width=8, depth=depth, grad_inputs=2, dtype=F64)  # reads inputs 1, 3 and 4
    columns = torch.tensor([1, 3, 4])
    z = torch.randn(6, 5, dtype=F64)
    out, grad = mlp_forward_and_input_grad(summed_layers(first, second, columns, 0.25), "silu", z, 4)
    out_a, grad_a = first.forward_and_input_grad(z)
    out_b, grad_b = second.forward_and_input_grad(z[:, columns])
    torch.testing.assert_close(out, 0.25 * out_a + out_b, rtol=1e-14, atol=1e-14)
    expected = 0.25 * grad_a
    expected[..., [1, 3]] += grad_b  # the second network's state inputs are inputs 1 and 3
    torch.testing.assert_close(grad, expected, rtol=1e-14, atol=1e-14)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="activation must be one of"):
        GradientMLP(2, 1, activation="relu")
    with pytest.raises(ValueError, match="width and depth must be >= 1"):
        GradientMLP(2, 1, depth=0)


@pytest.mark.filterwarnings(JIT_WARNING)
@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("depth", [1, 3])
def test_forward_tangents_equal_the_hessian(activation, depth):
    """A dual input outside grad mode takes the hand-written tangent rule: the output's tangent is
    the Jacobian times the direction, the input gradient's the Hessian rows times it (double
    reverse-mode autograd of the plain forward pass, an independent computation)."""
    torch.manual_seed(2)
    mlp = GradientMLP(5, 3, width=16, depth=depth, activation=activation, grad_inputs=4, dtype=F64)
    z, direction = torch.randn(7, 5, dtype=F64), torch.randn(7, 5, dtype=F64)  # the last input (time) moves too
    with torch.no_grad(), torch.autograd.forward_ad.dual_level():
        out, grad = mlp.forward_and_input_grad(torch.autograd.forward_ad.make_dual(z, direction))
        out_dot, grad_dot = (torch.autograd.forward_ad.unpack_dual(v).tangent for v in (out, grad))
        out, grad = (torch.autograd.forward_ad.unpack_dual(v).primal for v in (out, grad))
    plain_out, plain_grad = mlp.forward_and_input_grad(z)
    torch.testing.assert_close(out, plain_out, rtol=0, atol=0)  # the same operations as without tangents
    torch.testing.assert_close(grad, plain_grad, rtol=0, atol=0)
    for f in range(3):
        hessian = torch.stack([torch.autograd.functional.hessian(lambda v, f=f: mlp(v.unsqueeze(0))[0, f], z[p]) for p in range(7)])
        jacobian = torch.stack([torch.autograd.functional.jacobian(lambda v, f=f: mlp(v.unsqueeze(0))[0, f], z[p]) for p in range(7)])
        # round-off of two orderings of the same second derivatives
        torch.testing.assert_close(grad_dot[:, f], (hessian[:, :4] @ direction.unsqueeze(-1)).squeeze(-1), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(out_dot[:, f], (jacobian * direction).sum(-1), rtol=1e-10, atol=1e-12)


@pytest.mark.filterwarnings(JIT_WARNING)
def test_forward_tangents_refuse_tangents_of_the_weights():
    mlp = GradientMLP(3, 1, width=4, dtype=F64)
    fwad = torch.autograd.forward_ad
    with torch.no_grad(), fwad.dual_level():
        weight = fwad.make_dual(mlp.hidden[0].weight.detach(), torch.ones(4, 3, dtype=F64))
        layers = [(weight, mlp.hidden[0].bias.detach()), *[(w.detach(), b.detach()) for w, b in mlp.layers[1:]]]
        z = fwad.make_dual(torch.zeros(2, 3, dtype=F64), torch.ones(2, 3, dtype=F64))
        with pytest.raises(NotImplementedError, match="along the input only"):
            mlp_forward_and_input_grad(layers, "silu", z, 3)
