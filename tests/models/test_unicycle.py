"""The unicycle: drift and control matrix in closed form."""

import math

import pytest
import torch

from torch_lsoc.continuous import ControlAffineSDE
from torch_lsoc.models import Unicycle

F64 = torch.float64


def test_unicycle_drift_and_control_matrix():
    x = torch.tensor([[1.0, 2.0, 0.5, math.pi / 3], [0.0, 0.0, -2.0, 0.0]], dtype=F64)
    f = Unicycle().drift(x, 0.0)
    assert torch.allclose(f, torch.tensor([[0.25, 0.5 * math.sqrt(3) / 2, 0, 0], [-2.0, 0, 0, 0]], dtype=F64))
    b = Unicycle().control_matrix(x)
    assert b.shape == (2, 4, 2) and b.dtype == F64
    v = torch.tensor([[0.3, -0.1], [1.0, 2.0]], dtype=F64)
    assert torch.equal(Unicycle().apply_control(x, v), (b @ v.unsqueeze(-1)).squeeze(-1))
    g = torch.randn(3, 2, 4, dtype=F64)  # F = 3 gradients at the two states
    assert torch.equal(Unicycle().control_adjoint(x, g), (b.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1))


@pytest.mark.parametrize("dtype, tol", [(F64, 1e-13), (torch.float32, 2e-5)])
def test_the_closed_form_horizon_is_the_step_loop(dtype, tol):
    gen = torch.Generator().manual_seed(0)
    controls = (3 * torch.randn(30, 64, 3, 2, generator=gen, dtype=F64)).to(dtype)
    starts = (  # one start per rollout, one start shared by stride-0 expansion (how rollouts come), one start broadcast
        torch.randn(64, 3, 4, generator=gen, dtype=F64).to(dtype),
        torch.randn(3, 4, generator=gen, dtype=F64).to(dtype).expand(64, 3, 4),
        torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=dtype),
    )
    for x0 in starts:
        states = Unicycle().integrate(x0, controls, 0.0, 0.1)
        expected = ControlAffineSDE.integrate(Unicycle(), x0, controls, 0.0, 0.1)  # the base class's step loop
        assert states.shape == (31, 64, 3, 4) and states.dtype == dtype
        # The prefix sums group the additions differently from the steps: rounding only (|x| < 100 here).
        torch.testing.assert_close(states, expected, rtol=tol, atol=tol * 100)
        assert torch.equal(states[0], x0.expand(64, 3, 4))


def test_the_closed_forms_states_are_its_own_after_another_call():
    # Its temporaries are kept buffers, reused by the next call: the states it returns must not be one.
    gen = torch.Generator().manual_seed(1)
    x0 = torch.randn(64, 3, 4, generator=gen, dtype=F64)
    first = Unicycle().integrate(x0, torch.randn(20, 64, 3, 2, generator=gen, dtype=F64), 0.0, 0.1)
    kept = first.clone()
    second = Unicycle().integrate(x0, torch.randn(20, 64, 3, 2, generator=gen, dtype=F64), 0.0, 0.1)
    assert torch.equal(first, kept) and not torch.equal(first, second)


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")  # raised inside torch.func.jvp
@pytest.mark.parametrize("team", [False, True])
@pytest.mark.parametrize("mode", ["forward_ad", "func_jvp"])
def test_forward_mode_derivatives_of_the_horizon_are_finite_differences(team, mode):
    # Forward-mode tangents report requires_grad=False, yet refuse the closed form's out= writes:
    # they take the step loop, as reverse mode does.
    from torch.autograd import forward_ad

    from torch_lsoc.continuous import TeamDynamics

    model = TeamDynamics.replicate(Unicycle(), 3) if team else Unicycle()
    gen = torch.Generator().manual_seed(2)
    x0 = torch.randn(5, model.nx, generator=gen, dtype=F64)
    controls = torch.randn(6, 5, model.nu, generator=gen, dtype=F64)
    dx, dc = torch.randn_like(x0), torch.randn_like(controls)

    def f(x, c):
        return model.integrate(x, c, 0.0, 0.1)

    eps = 1e-6
    finite_difference = (f(x0 + eps * dx, controls + eps * dc) - f(x0 - eps * dx, controls - eps * dc)) / (2 * eps)
    if mode == "forward_ad":
        with forward_ad.dual_level():
            primal, tangent = forward_ad.unpack_dual(f(forward_ad.make_dual(x0, dx), forward_ad.make_dual(controls, dc)))
    else:
        primal, tangent = torch.func.jvp(f, (x0, controls), (dx, dc))
    torch.testing.assert_close(primal, f(x0, controls), rtol=1e-13, atol=1e-13)  # the step loop: the closed form to rounding
    # Central differences: truncation ~eps²|f'''| and rounding ~1e-16·|x|/eps (|x| < 10 here) stay below 1e-7.
    torch.testing.assert_close(tangent, finite_difference, rtol=0, atol=1e-7)
