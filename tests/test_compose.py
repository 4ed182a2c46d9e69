import math

import pytest
import torch

from torch_lsoc import (
    compose_controls,
    compose_final_cost,
    compose_log_z,
    kernel_log_weights,
    kernel_weights,
    log_mixing_weights,
    mixing_weights,
)


def test_kernel_weights_formula():
    targets = torch.tensor([[2.0, 2.0], [3.0, 3.0]], dtype=torch.float64)
    new = torch.tensor([2.0, 3.0], dtype=torch.float64)
    # Per-coordinate precision (row 1, column 4): exp(-½·4·1) for component 1, exp(-½·1·1) for 2.
    w = kernel_weights(targets, new, [1.0, 4.0])
    expected = torch.tensor([math.exp(-2.0), math.exp(-0.5)], dtype=torch.float64)
    torch.testing.assert_close(w, expected / expected.sum(), rtol=1e-12, atol=0)
    # Equidistant target: a scalar precision gives (½, ½) whatever its value.
    torch.testing.assert_close(kernel_weights(targets, new, 7.0), torch.tensor([0.5, 0.5], dtype=w.dtype))


def test_log_weights_survive_float32_underflow():
    targets = torch.tensor([[0.0], [14.0]], dtype=torch.float32)
    log_w = kernel_log_weights(targets, torch.tensor([0.0]), 1.0)  # w̄_2 = e^-98 underflows float32
    assert torch.isfinite(log_w).all()
    assert abs(log_w[1].item() + 98.0) < 1e-4


@pytest.mark.parametrize("precision", [torch.tensor([1.0, 2.0, 3.0]), -1.0, float("nan"), torch.ones(2, 2)])
def test_bad_precision(precision):
    with pytest.raises(ValueError, match="precision"):
        kernel_log_weights(torch.zeros(2, 2), torch.zeros(2), precision)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_targets_are_refused_not_turned_into_nan_weights(bad):
    targets = torch.tensor([[2.0, 2.0], [3.0, 3.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"new_target must be finite, got .* at index \(0,\)"):
        kernel_log_weights(targets, torch.tensor([bad, 3.0], dtype=torch.float64), 1.0)
    with pytest.raises(ValueError, match=r"component_targets must be finite, got .* at index \(1, 1\)"):
        kernel_log_weights(targets.index_put((torch.tensor(1), torch.tensor(1)), torch.tensor(bad, dtype=torch.float64)),
                           torch.tensor([2.0, 3.0], dtype=torch.float64), 1.0)


def test_shape_errors():
    with pytest.raises(ValueError, match="new_target"):
        kernel_log_weights(torch.zeros(2, 3), torch.zeros(2), 1.0)
    with pytest.raises(ValueError, match="log_weights"):
        compose_log_z(torch.zeros(3, 4), torch.zeros(2))
    with pytest.raises(ValueError, match="controls"):
        compose_controls(torch.zeros(2, 5, 2), torch.zeros(2, 4), torch.zeros(2))


def test_composite_final_cost_matches_log_z_mixture():
    h = torch.rand(3, 6, dtype=torch.float64) * 10
    log_w = torch.log_softmax(torch.randn(3, dtype=torch.float64), 0)
    lam = 0.7
    # log Z on the boundary is -h/λ: composing either side must agree.
    torch.testing.assert_close(-compose_final_cost(h, log_w, lam) / lam, compose_log_z(-h / lam, log_w), rtol=1e-13, atol=1e-13)


def test_compose_controls_is_weighted_mean():
    u = torch.randn(2, 4, 3, dtype=torch.float64)
    log_z = torch.randn(2, 4, dtype=torch.float64)
    log_w = torch.log(torch.tensor([0.3, 0.7], dtype=torch.float64))
    W = mixing_weights(log_z, log_w)
    torch.testing.assert_close(W.sum(0), torch.ones(4, dtype=torch.float64))
    torch.testing.assert_close(compose_controls(u, log_z, log_w), (W[..., None] * u).sum(0))


def test_log_mixing_weights_keep_tiny_weights():
    log_z = torch.tensor([[0.0], [-800.0]], dtype=torch.float64)  # W_2 = e^-800 underflows float64
    log_w = torch.zeros(2, dtype=torch.float64)
    log_mix = log_mixing_weights(log_z, log_w)
    assert mixing_weights(log_z, log_w)[1] == 0 and log_mix[1].item() == pytest.approx(-800.0, abs=1e-9)


@pytest.mark.parametrize("compose", [compose_log_z, compose_final_cost, mixing_weights, log_mixing_weights])
@pytest.mark.parametrize(
    ("log_w", "message"),
    [
        ([math.nan, 0.0], "log_weights must be finite or -inf .*, got nan for task 0"),
        ([0.0, math.inf], "log_weights must be finite or -inf .*, got inf for task 1"),
        ([-math.inf, -math.inf], "log_weights are -inf for all 2 tasks"),
    ],
)
def test_log_weights_that_would_give_nan_are_refused_naming_the_task(compose, log_w, message):
    values = torch.randn(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=message):
        compose(values, torch.tensor(log_w, dtype=torch.float64))


def test_a_task_left_out_with_minus_inf_is_the_other_task_alone():
    values = torch.randn(2, 3, dtype=torch.float64)
    log_w = torch.tensor([-math.inf, 0.0], dtype=torch.float64)
    torch.testing.assert_close(compose_log_z(values, log_w), values[1], rtol=0, atol=0)
    torch.testing.assert_close(mixing_weights(values, log_w), torch.tensor([[0.0] * 3, [1.0] * 3], dtype=torch.float64), rtol=0, atol=0)
