"""log G[Z] and policy expectations against the dense joint matrix, with costs of both signs."""

import torch

from torch_lsoc.discrete import KroneckerPassive, log_gain
from torch_lsoc.discrete._expectation import policy_expectation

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
