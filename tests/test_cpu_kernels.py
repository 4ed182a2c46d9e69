"""numpy's in-place exp and log on CPU tensors: torch's values to within rounding, torch's special cases."""

import math

import pytest
import torch

from torch_lsoc._cpu_kernels import exp_, log_, log_into


def wide_samples(dtype):
    """Values over the whole finite range of exp's and log's arguments, and the special ones."""
    info = torch.finfo(dtype)
    top = math.log(info.max)
    arguments = torch.linspace(-1.1 * top, 1.1 * top, 20_001, dtype=torch.float64).to(dtype)
    magnitudes = torch.logspace(math.log10(info.tiny) - 5, math.log10(info.max), 20_001, dtype=torch.float64).to(dtype)
    special = torch.tensor([0.0, -0.0, math.inf, -math.inf, math.nan, -1.0, 1.0, info.tiny / 4], dtype=dtype)
    return torch.cat([arguments, magnitudes, special])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("ours,theirs", [(exp_, torch.exp), (log_, torch.log)], ids=["exp", "log"])
def test_the_values_are_torchs_to_within_two_roundings(dtype, ours, theirs):
    x = wide_samples(dtype)
    expected = theirs(x)
    out = x.clone()
    pointer = out.data_ptr()
    assert ours(out) is out and out.data_ptr() == pointer  # in place, on the tensor's own memory
    same_class = (torch.isnan(out) == torch.isnan(expected)) & (torch.isinf(out) == torch.isinf(expected))
    assert bool(same_class.all())  # NaN, ±inf and the zeros where torch gives them
    finite = torch.isfinite(expected)
    assert torch.equal(out[~finite & ~torch.isnan(expected)], expected[~finite & ~torch.isnan(expected)])
    # Two roundings of the result bound the difference of two faithful implementations (plus
    # torch.finfo.tiny where a result is subnormal and has fewer digits).
    eps, tiny = torch.finfo(dtype).eps, torch.finfo(dtype).tiny
    bound = 2 * eps * expected[finite].abs() + tiny
    assert bool(((out[finite] - expected[finite]).abs() <= bound).all())


def test_a_strided_view_is_written_in_place_and_nothing_else():
    base = torch.linspace(-3, 3, 40, dtype=torch.float64).reshape(5, 8)
    x = base.clone()
    view = x[:, ::3]
    exp_(view)
    expected = base.clone()
    expected[:, ::3] = base[:, ::3].exp()
    assert torch.allclose(x, expected, rtol=4e-16, atol=0)


def test_an_expanded_tensor_is_refused_as_torch_refuses_it():
    x = torch.ones(3, dtype=torch.float64).expand(4, 3)
    with pytest.raises(RuntimeError, match="single memory location"):
        log_(x)


def test_a_tensor_autograd_tracks_keeps_its_gradient():
    leaf = torch.linspace(0.5, 2.0, 7, dtype=torch.float64, requires_grad=True)
    y = leaf * 1.0  # not a leaf: in-place is allowed and recorded
    log_(y).sum().backward()
    assert torch.allclose(leaf.grad, 1 / leaf.detach(), rtol=1e-15, atol=0)


def test_other_dtypes_take_torchs_kernel():
    x = torch.linspace(-2, 2, 9, dtype=torch.bfloat16)
    assert torch.equal(exp_(x.clone()), x.exp())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_log_into_writes_torchs_log_into_out_and_leaves_its_input(dtype):
    x = wide_samples(dtype)
    before, out = x.clone(), torch.empty_like(x)
    assert log_into(x, out) is out
    torch.testing.assert_close(x, before, rtol=0, atol=0, equal_nan=True)  # unchanged, to the bit
    expected = torch.log(x)
    assert torch.equal(torch.isnan(out), torch.isnan(expected))
    finite = torch.isfinite(expected)
    assert torch.equal(out[~finite & ~torch.isnan(expected)], expected[~finite & ~torch.isnan(expected)])
    eps = torch.finfo(dtype).eps
    assert bool(((out[finite] - expected[finite]).abs() <= 2 * eps * expected[finite].abs() + torch.finfo(dtype).tiny).all())


def test_log_into_a_strided_out_writes_only_its_view_and_other_dtypes_take_torchs_kernel():
    x = torch.linspace(0.5, 4.0, 12, dtype=torch.float64)
    base = torch.zeros(12, 2, dtype=torch.float64)
    assert log_into(x, base[:, 0]) is not None
    torch.testing.assert_close(base[:, 0], torch.log(x), rtol=4e-16, atol=0)
    assert torch.equal(base[:, 1], torch.zeros(12, dtype=torch.float64))
    half = x.to(torch.bfloat16)
    assert torch.equal(log_into(half, torch.empty_like(half)), torch.log(half))


def test_a_tensor_autograd_saved_and_changed_since_is_refused_at_backward():
    # numpy's write bypassed the version counter: the gradient used the new values (e^x instead of x).
    a = torch.ones(3, dtype=torch.float64, requires_grad=True)
    x = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    y = (a * x).sum()  # saves x for a's gradient
    exp_(x)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        y.backward()


def test_an_inference_tensor_outside_inference_mode_is_refused_as_torch_refuses_it():
    with torch.inference_mode():
        t = torch.ones(4, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="Inplace update to inference tensor outside InferenceMode"):
        log_(t)
