"""log G[Z] and policy expectations against the dense joint matrix, with costs of both signs."""

import math

import torch

from torch_lsoc.discrete import KroneckerPassive, log_gain
from torch_lsoc.discrete._expectation import linear_expectation, policy_expectation

from .oracles import random_stochastic

F64 = torch.float64


def test_log_gain_and_the_policy_expectation_are_the_dense_products():
    g = torch.Generator().manual_seed(2)
    passive = KroneckerPassive([random_stochastic(4, generator=g), random_stochastic(6, generator=g)])
    P = passive.dense()  # (24, 24)
    log_z = torch.randn(2, 4, 6, generator=g, dtype=F64) * 30  # spans e^±90: a per-state max matters
    expected = torch.logsumexp(P.log()[None] + log_z.reshape(2, 1, 24), dim=-1).reshape(2, 4, 6)
    torch.testing.assert_close(log_gain(log_z, passive), expected, rtol=1e-12, atol=1e-12)
    potential = torch.randn(2, 4, 6, generator=g, dtype=F64) * 3
    expect, normaliser = policy_expectation(potential, passive)
    u = torch.softmax(P.log()[None] + potential.reshape(2, 1, 24), dim=-1)  # (F, 24, 24) u ∝ p̄ e^potential
    for cost in (torch.rand(2, 4, 6, generator=g, dtype=F64) * 5, torch.randn(2, 4, 6, generator=g, dtype=F64) * 5):
        dense = (u @ cost.reshape(2, 24, 1)).reshape(2, 4, 6)
        torch.testing.assert_close(expect(cost), dense, rtol=1e-11, atol=1e-11)  # shifted for negative costs: abs error ~eps·max|g|
    torch.testing.assert_close(normaliser, log_gain(potential, passive), rtol=0, atol=0)


def test_the_linear_expectation_is_the_dense_product_for_costs_of_both_signs_and_declines_a_wide_spread():
    """GMRES's operator: linear space where every normaliser is within 550 nats of its task's max
    (absolute error ~ eps · E|v|); ``None`` beyond, where the shifted log-space form takes over."""
    g = torch.Generator().manual_seed(4)
    passive = KroneckerPassive([random_stochastic(4, generator=g), random_stochastic(6, generator=g)])
    P = passive.dense()
    potential = torch.randn(2, 4, 6, generator=g, dtype=F64) * 30
    potential[1, 0, 0] = -math.inf  # u = 0 there
    _, normaliser = policy_expectation(potential, passive)
    expect = linear_expectation(potential, normaliser, passive)
    u = torch.softmax(P.log()[None] + potential.reshape(2, 1, 24), dim=-1)
    v = torch.randn(2, 4, 6, generator=g, dtype=F64) * 5
    dense = (u @ v.reshape(2, 24, 1)).reshape(2, 4, 6)
    torch.testing.assert_close(expect(v), dense, rtol=1e-12, atol=1e-12)
    # The first member stays put: the states of its row 0 see only each other, 600 below the task's max.
    stay = KroneckerPassive([torch.eye(4, dtype=F64), random_stochastic(6, generator=g)])
    wide = torch.randn(2, 4, 6, generator=g, dtype=F64)
    assert linear_expectation(wide, policy_expectation(wide, stay)[1], stay) is not None
    wide[0, 0] -= 600.0
    assert linear_expectation(wide, policy_expectation(wide, stay)[1], stay) is None
