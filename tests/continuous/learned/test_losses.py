"""Path-space losses on the closed-form Brownian value: the truth sits at the discretisation floor."""

import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE
from torch_lsoc.continuous.learned import path_loss, step_terms

from ..oracles import F64, BrownianValue, brownian_training_paths

SIGMA, LAM, T = 0.8, 1.0, 1.0
GOALS = torch.tensor([[1.0, -0.5], [-1.0, 1.0]], dtype=F64)
ALPHAS = torch.tensor([1.0, 1.5], dtype=F64)
DYNAMICS = LinearSDE.brownian(2, dtype=F64)
NOISE = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)


def paths(dt, n_paths=4000, seed=0):
    """Paths under the true optimal controls (half follow each task), starting at random steps."""
    return brownian_training_paths(GOALS, ALPHAS, SIGMA, LAM, T, dt, n_paths, seed)


def loss(kind, value, batch):
    terms = step_terms(value, DYNAMICS, NOISE, None, batch)
    return path_loss(kind, *terms, batch.active, value.value_scale)[0].item()


def test_true_value_sits_at_a_floor_that_vanishes_with_dt():
    """For the true V, R_n is a sum of per-step Itô remainders (variance ~ dt² each, ~ (T − t)/dt of
    them) and of the O(dt²) drift of the Euler step: the path loss of the truth shrinks like dt."""
    truth = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T)
    floor = {dt: loss("path", truth, paths(dt)) for dt in (0.1, 0.025)}
    assert 0.1 < floor[0.025] / floor[0.1] < 0.35  # dt ratio 0.25; not a constant floor
    # The one-step residual of the truth is one remainder: ~ dt² per step.
    one_step = {dt: loss("one_step", truth, paths(dt)) for dt in (0.1, 0.025)}
    assert one_step[0.025] / one_step[0.1] < 0.1


def test_a_wrong_value_is_far_above_the_floor_of_the_path_loss_only():
    """An O(1) error in ∇V adds ~ dt per step to R_n's variance and accumulates along the path, but
    only ~ dt² to a one-step residual (as its floor does): the path loss separates it far better."""
    batch = paths(0.025)
    truth = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T)
    wrong = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T, shift=lambda x, t: (T - t) * x[..., 0].expand(2, *x.shape[:-1]))
    assert loss("path", wrong, batch) > 20 * loss("path", truth, batch)
    assert 1 < loss("one_step", wrong, batch) / loss("one_step", truth, batch) < 8


def test_log_variance_loss_is_blind_to_a_shift_in_time_alone():
    batch = paths(0.05)
    truth = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T)
    shifted = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T, shift=lambda x, t: (T - t) * torch.ones(2, *x.shape[:-1], dtype=F64))
    assert abs(loss("log_variance", shifted, batch) - loss("log_variance", truth, batch)) < 1e-12
    assert loss("path", shifted, batch) > 10 * loss("path", truth, batch)


def test_a_per_task_mask_takes_each_tasks_part_on_its_own_paths():
    """``active (F, N, B)``: task f's part equals the loss of task f on the sub-batch of paths that follow it."""
    batch = paths(0.05, n_paths=400)
    wrong = BrownianValue(GOALS, ALPHAS, SIGMA, LAM, T, shift=lambda x, t: (T - t) * x[..., 0].expand(2, *x.shape[:-1]))
    value, increments, final = step_terms(wrong, DYNAMICS, NOISE, None, batch)
    own = batch.follows == torch.arange(2).unsqueeze(1)  # (F, B)
    for kind in ("path", "log_variance", "one_step"):
        _, per_task = path_loss(kind, value, increments, final, batch.active.unsqueeze(0) & own.unsqueeze(1), wrong.value_scale)
        for f in range(2):
            keep = own[f]
            _, alone = path_loss(kind, value[:, :, keep], increments[:, :, keep], final[:, keep], batch.active[:, keep], wrong.value_scale)
            assert torch.allclose(per_task[f], alone[f], rtol=1e-12, atol=0)
        _, every = path_loss(kind, value, increments, final, batch.active, wrong.value_scale)
        assert not torch.allclose(per_task, every, rtol=1e-3)  # the mask matters
