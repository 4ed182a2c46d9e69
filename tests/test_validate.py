"""The dtype policy and the named tolerances shared by both time settings."""

import math

import pytest
import torch

from torch_lsoc import compose_log_z
from torch_lsoc._validate import TOLERANCES, as_float, check_like, check_positive_int, tolerance
from torch_lsoc.continuous import ControlNoise

F32, F64 = torch.float32, torch.float64


def test_numbers_and_lists_take_the_given_dtype_or_torchs_default():
    assert as_float("x", [0.5, 1.0], F64).dtype == F64
    assert as_float("x", 2.0).dtype == torch.get_default_dtype()
    assert ControlNoise([0.5, 0.5]).sigma.dtype == torch.get_default_dtype()
    assert ControlNoise([0.5, 0.5], dtype=F64).sigma.dtype == F64


def test_a_tensor_of_another_dtype_is_refused_naming_both_not_cast():
    with pytest.raises(TypeError, match="x is torch.float32, expected torch.float64"):
        as_float("x", torch.ones(2, dtype=F32), F64)
    with pytest.raises(TypeError, match="x must be float32 or float64, got torch.int64"):
        as_float("x", torch.ones(2, dtype=torch.long))
    same = torch.ones(2, dtype=F64)
    assert as_float("x", same, F64) is same  # never copied either
    with pytest.raises(TypeError, match="log_weights is torch.float32, expected torch.float64"):
        compose_log_z(torch.zeros(2, 3, dtype=F64), torch.zeros(2, dtype=F32))
    with pytest.raises(TypeError, match=r"h is torch.float32 on cpu, but P is torch.float64 on cpu: convert one of them"):
        check_like(torch.ones(1), "h", F64, torch.device("cpu"))


def test_every_named_tolerance_has_both_dtypes_and_float32_is_the_looser():
    for name, by_dtype in TOLERANCES.items():
        assert set(by_dtype) == {F32, F64}, name
        assert tolerance(name, F32) > tolerance(name, F64) > 0, name


def test_kernel_weights_follow_the_policy_too():
    from torch_lsoc import kernel_log_weights

    assert kernel_log_weights([[0, 0], [2, 0]], [1, 0], 1.0).dtype == torch.get_default_dtype()
    with pytest.raises(TypeError, match="new_target is torch.float32, expected torch.float64"):
        kernel_log_weights(torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F32), 1.0)


@pytest.mark.parametrize("bad", [math.inf, math.nan, None, "5", 2.5, True, 0, -3])
def test_a_count_that_is_not_a_positive_whole_number_is_refused_naming_it(bad):
    # inf raised OverflowError, NaN "cannot convert float NaN to integer", None and "5" TypeErrors from int().
    with pytest.raises(ValueError, match="n_rollouts must be a positive integer"):
        check_positive_int("n_rollouts", bad)


def test_a_positive_whole_number_is_accepted_as_an_int():
    assert [check_positive_int("n", v) for v in (5, 5.0, torch.tensor(3))] == [5, 5, 3]


def test_noise_with_no_channel_is_refused():
    # sigma = [] failed in torch's min() with "operation does not have an identity".
    with pytest.raises(ValueError, match="sigma has no control channel"):
        ControlNoise([])
