"""The first-exit problem: its derived pieces written out by hand, and the refusals of bad input."""

import math

import pytest
import torch

from torch_lsoc.discrete import make_problem

F64 = torch.float64
P = torch.tensor([[0.5, 0.5, 0.0], [0.25, 0.5, 0.25], [0.0, 0.0, 1.0]], dtype=F64)


def test_the_boundary_carries_minus_h_over_lambda_and_the_interior_minus_q_over_lambda():
    q = torch.tensor([1.0, 2.0, 0.0], dtype=F64)
    boundary = torch.tensor([False, False, True])
    h = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 6.0]], dtype=F64)
    p = make_problem(P, q, boundary, h, lam=2.0)
    assert p.state_shape == (3,) and p.n_tasks == 2
    assert p.interior.tolist() == [True, True, False] and p.boundary_index.tolist() == [2]
    torch.testing.assert_close(p.neg_q_over_lam, torch.tensor([-0.5, -1.0, 0.0], dtype=F64), rtol=0, atol=0)
    assert p.log_z_boundary[:, 2].tolist() == [-1.5, -3.0]
    assert bool(torch.isneginf(p.log_z_boundary[:, :2]).all())  # interior entries of the boundary term: Z = 0


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (dict(P=P * 0.9), ValueError, "P must be row-stochastic: row 0 sums to 0.9"),
        (dict(q=torch.tensor([1.0, math.nan, 0.0], dtype=F64)), ValueError, "q must be finite: q1 = nan"),
        (dict(q=torch.tensor([-1.0, 0.0, 0.0], dtype=F64)), ValueError, "q must be >= 0: q0 = -1"),
        (dict(q=torch.tensor([0.0, 1.0, math.inf], dtype=F64)), ValueError, "q must be finite: q2 = inf"),
        (dict(q=torch.tensor([-1.0, math.nan, 0.0], dtype=F64)), ValueError, "q must be finite: q1 = nan"),  # before the sign
        (dict(boundary=torch.zeros(3, dtype=torch.bool)), ValueError, "the boundary is empty: a first-exit problem needs at least one absorbing state"),
        (dict(h=torch.zeros(0, 3, dtype=F64)), ValueError, "h has F = 0 tasks: give at least one final cost"),
        (dict(h=torch.zeros(1, 3, dtype=torch.float32)), TypeError, "h is torch.float32 on cpu, but P is torch.float64"),
        (dict(lam=0.0), ValueError, "lam must be finite and positive, got 0.0"),
    ],
)
def test_bad_input_is_refused_naming_it(change, error, message):
    args = dict(P=P, q=torch.zeros(3, dtype=F64), boundary=torch.tensor([False, False, True]), h=torch.zeros(1, 3, dtype=F64),
                lam=1.0) | change
    with pytest.raises(error, match=message):
        make_problem(args["P"], args["q"], args["boundary"], args["h"], args["lam"])
