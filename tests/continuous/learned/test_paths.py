"""Training paths: the masks, the AR(1) exploration, and the paths against a step-by-step recursion."""

import math

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE
from torch_lsoc.continuous.learned._paths import TrainingPaths, exploration_noise, own_paths, sample_training_paths

from ..oracles import own_task

F64 = torch.float64


class QuadraticValue:
    """``V^f(x) = ½ c_f |x|²`` for every time: ``∇V^f = c_f x`` (a stand-in for a network)."""

    lam = 0.5

    def __init__(self, scales):
        self.scales = torch.tensor(scales, dtype=F64)

    def value_and_grad_unchecked(self, x, t, params, heads=None):
        c = self.scales.reshape(-1, *(1,) * x.ndim)
        return own_task(0.5 * c[..., 0] * (x * x).sum(-1), c * x, heads)


def test_masks_mark_the_steps_after_each_start_and_the_task_each_path_follows():
    paths = TrainingPaths(torch.zeros(4, 3, 1), torch.zeros(3, 3, 1), torch.zeros(3, 3, 1), torch.arange(4.0),
                          torch.tensor([0, 2, 3]), None, torch.tensor([1, 0, 1]))  # fmt: skip
    assert torch.equal(paths.active, torch.tensor([[True, False, False], [True, False, False], [True, True, False]]))
    assert torch.equal(own_paths(paths.follows, 2), torch.tensor([[False, True, False], [True, False, True]]))


def test_exploration_is_the_ar1_recursion_of_its_draws_with_the_stationary_spread():
    std, rho, shape = torch.tensor([0.3, 2.0], dtype=F64), 0.8, (6, 4, 2)
    like = torch.zeros((), dtype=F64)
    iid = exploration_noise(shape, std, 0.0, torch.Generator().manual_seed(1), like)
    ar = exploration_noise(shape, std, rho, torch.Generator().manual_seed(1), like)
    assert torch.equal(iid, torch.randn(shape, generator=torch.Generator().manual_seed(1), dtype=F64) * std)
    expected = iid.clone()
    for n in range(1, shape[0]):
        expected[n] = rho * expected[n - 1] + math.sqrt(1 - rho**2) * iid[n]
    torch.testing.assert_close(ar, expected, rtol=1e-14, atol=1e-15)  # the same recursion, round-off only
    # Stationary: s.d. std at every step, lag-1 correlation ρ. 20 000 paths: the s.d. estimate's own
    # s.e. is 1/√(2·20 000) = 0.5 %, the correlation's √((1 + ρ²)/20 000) = 0.009; 3 % and 0.05 are > 5 s.e.
    many = exploration_noise((5, 20_000, 2), std, rho, torch.Generator().manual_seed(2), like)
    torch.testing.assert_close(many.std(1), std.expand(5, 2), rtol=0.03, atol=0.0)
    lag1 = (many[1:] * many[:-1]).mean(1) / std**2
    torch.testing.assert_close(lag1, torch.full((4, 2), rho, dtype=F64), rtol=0.0, atol=0.05)


def test_uncontrolled_paths_are_the_noise_and_wait_at_their_start():
    dyn, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.tensor([0.5, 0.2], dtype=F64), 0.5)
    x0, start, dt = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=F64), torch.tensor([0, 3]), 0.1
    paths = sample_training_paths(None, dyn, noise, x0, start, dt=dt, n_steps=5, params=None, follows=torch.tensor([0, 0]),
                                  exploration=torch.zeros(2, dtype=F64), correlation=0.0,
                                  generator=torch.Generator().manual_seed(3), controlled=False)  # fmt: skip
    assert paths.states.shape == (6, 2, 2) and paths.controls.shape == paths.noise.shape == (5, 2, 2)
    assert torch.equal(paths.controls, torch.zeros_like(paths.controls))
    # The noise drawn first from the generator, the Brownian increments of every step.
    assert torch.equal(paths.noise, torch.randn((5, 2, 2), generator=torch.Generator().manual_seed(3), dtype=F64))
    torch.testing.assert_close(paths.times, torch.arange(6, dtype=F64) * dt, rtol=0, atol=1e-15)
    steps = paths.states[1:] - paths.states[:-1]  # dx = σ Δw = σ √dt z where the path has started
    expected = torch.where(paths.active.unsqueeze(-1), paths.noise * noise.sigma_diagonal * math.sqrt(dt), 0.0)
    torch.testing.assert_close(steps, expected, rtol=1e-12, atol=1e-15)  # a difference of two states: float64 round-off
    assert torch.equal(paths.states[:4, 1], x0[1].expand(4, 2))


@pytest.mark.parametrize("limit", [None, 0.05])
def test_controlled_paths_apply_the_followed_tasks_lsoc_control(limit):
    """``u = σσᵀ∇log Z = −σσᵀ c_f x / λ`` of the task each path follows, clamped to ``limit``."""
    dyn, noise = LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.tensor([0.5, 0.2], dtype=F64), 0.5)
    value = QuadraticValue([1.0, 3.0])
    x0 = torch.tensor([[1.0, -1.0], [0.5, 2.0], [-1.0, 0.3]], dtype=F64)
    follows = torch.tensor([1, 0, 1])
    paths = sample_training_paths(value, dyn, noise, x0, torch.zeros(3, dtype=torch.long), dt=0.1, n_steps=4, params=None,
                                  follows=follows, exploration=torch.zeros(2, dtype=F64), correlation=0.0,
                                  generator=torch.Generator().manual_seed(4),
                                  control_limit=None if limit is None else torch.full((2,), limit, dtype=F64))  # fmt: skip
    c = value.scales[follows].unsqueeze(-1)
    expected = -(c * paths.states[:-1]) * noise.sigma_diagonal**2 / value.lam
    if limit is not None:
        expected = expected.clamp(-limit, limit)
        assert bool((paths.controls.abs() <= limit).all())
    torch.testing.assert_close(paths.controls, expected, rtol=1e-12, atol=1e-15)  # the same products, round-off only
