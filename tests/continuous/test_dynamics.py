"""Dynamics: the linear SDE built in one dtype and converted to another; whole horizons against the step loop."""

import pytest
import torch

from torch_lsoc.continuous import LinearSDE

from .oracles import F64


def test_linear_sde_follows_dtype_via_to():
    sde = LinearSDE.brownian(2, dtype=F64).to(torch.float32)
    assert sde.dtype == torch.float32 and sde.A.dtype == torch.float32
    assert sde.drift(torch.ones(3, 2), 0.0).dtype == torch.float32


def step_loop(dynamics, x0, controls, t0, dt):
    """Euler–Maruyama written out: the oracle of every ``integrate``."""
    states = [x0.expand(*controls.shape[1:-1], dynamics.nx)]
    for n in range(controls.shape[0]):
        states.append(states[-1] + dt * (dynamics.drift(states[-1], t0 + n * dt) + dynamics.apply_control(states[-1], controls[n])))
    return torch.stack(states)


@pytest.mark.parametrize("horizon", [15, 200], ids=["closed_form", "step_loop"])  # (T+1)·nx = 32 and 402 states
def test_a_linear_horizon_in_one_matmul_is_the_step_loop(horizon):
    g = torch.Generator().manual_seed(0)
    sde = LinearSDE(torch.tensor([[0.0, 1.0], [-2.0, -0.3]], dtype=F64), torch.tensor([[0.0], [1.0]], dtype=F64))
    x0 = torch.randn(4, 2, generator=g, dtype=F64)
    controls = torch.randn(horizon, 3, 4, 1, generator=g, dtype=F64)
    states = sde.integrate(x0, controls, 0.0, 0.05)
    assert states.shape == (horizon + 1, 3, 4, 2)
    expected = step_loop(sde, x0, controls, 0.0, 0.05)
    # Mⁿ and the sums round differently from n steps: a few ulps per step of |x| (here |x| < 20).
    torch.testing.assert_close(states, expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(states[0], x0.expand(3, 4, 2))


def test_the_closed_forms_cache_follows_the_step_and_the_dtype():
    sde = LinearSDE(torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=F64), torch.eye(2, dtype=F64))
    controls = torch.ones(5, 2, dtype=F64)
    a, b = sde.integrate(torch.zeros(2, dtype=F64), controls, 0.0, 0.1), sde.integrate(torch.zeros(2, dtype=F64), controls, 0.0, 0.2)
    torch.testing.assert_close(b, step_loop(sde, torch.zeros(2, dtype=F64), controls, 0.0, 0.2), rtol=1e-13, atol=1e-14)
    assert not torch.allclose(a, b)
    narrow = sde.to(torch.float32)  # shares the cached transfer matrix of float64, and must not use it
    states = narrow.integrate(torch.zeros(2), controls.float(), 0.0, 0.2)
    assert states.dtype == torch.float32
    torch.testing.assert_close(states, b.float(), rtol=1e-6, atol=1e-6)


def test_a_linear_sdes_control_of_a_gradient_is_b_transposed_times_it():
    gen = torch.Generator().manual_seed(3)
    sde = LinearSDE(torch.randn(3, 3, generator=gen, dtype=F64), torch.randn(3, 2, generator=gen, dtype=F64))
    x, g = torch.randn(5, 3, generator=gen, dtype=F64), torch.randn(4, 5, 3, generator=gen, dtype=F64)
    expected = torch.einsum("xu,fbx->fbu", sde.B, g)
    torch.testing.assert_close(sde.control_adjoint(x, g), expected, rtol=1e-14, atol=1e-14)
    # The base class's general form, through B(x), gives the same.
    torch.testing.assert_close(super(LinearSDE, sde).control_adjoint(x, g), expected, rtol=1e-14, atol=1e-14)


def test_the_closed_form_follows_in_place_changes_and_reassignments_of_a_and_b():
    A, x0 = torch.zeros(2, 2, dtype=F64), torch.tensor([1.0, -1.0], dtype=F64)
    sde = LinearSDE(A, torch.eye(2, dtype=F64))
    controls = torch.ones(10, 2, dtype=F64)
    sde.integrate(x0, controls, 0.0, 0.1)  # fills the cache for this T and dt
    A[0, 1], A[1, 0] = 2.0, -3.0  # the caller's tensor is the model's A
    # Mⁿ against n steps: a few ulps per step of |x| < 10.
    torch.testing.assert_close(sde.integrate(x0, controls, 0.0, 0.1), step_loop(sde, x0, controls, 0.0, 0.1), rtol=1e-13, atol=1e-13)
    sde.B = 3 * torch.eye(2, dtype=F64)
    torch.testing.assert_close(sde.integrate(x0, controls, 0.0, 0.1), step_loop(sde, x0, controls, 0.0, 0.1), rtol=1e-13, atol=1e-13)


def test_a_closed_form_built_under_inference_mode_does_not_serve_autograd():
    # The cached transfer matrix was an inference tensor: "Inference tensors cannot be saved for backward".
    sde = LinearSDE(-0.1 * torch.eye(2, dtype=F64), torch.ones(2, 1, dtype=F64))
    with torch.inference_mode():
        sde.integrate(torch.zeros(2, 2, dtype=F64), torch.zeros(9, 2, 1, dtype=F64), 0.0, 0.1)
    controls = torch.ones(9, 2, 1, dtype=F64, requires_grad=True)
    sde.integrate(torch.zeros(2, 2, dtype=F64), controls, 0.0, 0.1).sum().backward()
    expected = torch.autograd.grad(step_loop(sde, torch.zeros(2, 2, dtype=F64), controls, 0.0, 0.1).sum(), controls)[0]
    torch.testing.assert_close(controls.grad, expected, rtol=1e-12, atol=1e-12)  # the same sums, rounded differently


def test_a_trainable_a_gets_fresh_gradients_after_every_optimizer_step():
    A = torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))
    sde = LinearSDE(A, torch.eye(2, dtype=F64))
    x0, controls = torch.tensor([1.0, -1.0], dtype=F64), torch.ones(5, 2, dtype=F64)
    optimizer = torch.optim.SGD([A], lr=0.1)
    for _ in range(2):  # a cached transfer matrix would be stale here, and its graph freed by the first backward
        optimizer.zero_grad()
        sde.integrate(x0, controls, 0.0, 0.1)[-1].square().sum().backward()
        expected = torch.autograd.grad(step_loop(sde, x0, controls, 0.0, 0.1)[-1].square().sum(), A)[0]
        torch.testing.assert_close(A.grad, expected, rtol=1e-12, atol=1e-12)  # the same sums, rounded differently
        optimizer.step()
