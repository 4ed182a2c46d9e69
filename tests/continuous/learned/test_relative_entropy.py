"""The relative-entropy loss: the closed loop's expected cost, minimised by the optimal control."""

import math

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticFinalCost
from torch_lsoc.continuous.learned import TrainingConfig, ValueTrainer, closed_loop_costs, relative_entropy_loss

from ..oracles import F64, brownian_log_z
from .test_training import ALPHA, LAM, SIGMA, T, brownian, control_error, kill_and_resume


class ExactBrownianValue:
    """The closed-form value of 1-D Brownian motion with ``h = α x²/2``, with its control scaled by
    ``gain`` (1: optimal), in the interface the loss uses."""

    lam, n_tasks = LAM, 1

    def __init__(self, gain: float = 1.0):
        self.gain = gain
        self.final_cost = QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), ALPHA)

    def value_and_grad_unchecked(self, x, t, params=None):
        tau = T - t
        v = -LAM * brownian_log_z(x, torch.zeros(1, dtype=F64), ALPHA, SIGMA, LAM, tau)
        grad = ALPHA * x / (1 + ALPHA * SIGMA**2 * tau / LAM)
        return v.unsqueeze(0), self.gain * grad.unsqueeze(0)

    def final_value(self, x, params=None):
        return self.final_cost(x)


def mean_cost(gain: float, x0: float, paths: int = 20000, dt: float = 0.01) -> tuple[float, float]:
    dynamics = LinearSDE.brownian(1, dtype=F64)
    noise = ControlNoise(torch.tensor([SIGMA], dtype=F64), LAM)
    start = torch.zeros(paths, dtype=torch.long)
    x = torch.full((paths, 1), x0, dtype=F64)
    g = torch.Generator().manual_seed(3)
    cost, _ = closed_loop_costs(ExactBrownianValue(gain), dynamics, noise, None, x, start, dt=dt, n_steps=round(T / dt), params=None,
                                follows=torch.zeros(paths, dtype=torch.long), generator=g)
    return cost.mean().item(), cost.std().item() / math.sqrt(paths)


def test_the_optimal_closed_loop_costs_the_value():
    """E[∫ ½ u*ᵀRu* dt + h(x_T)] = V(x_0, 0) for the optimal control; the bound is 4 standard errors
    of the mean plus the Euler bias at dt = 0.01 (measured below 0.2 % of V here)."""
    x0 = 1.5
    value = -LAM * brownian_log_z(torch.tensor([[x0]], dtype=F64), torch.zeros(1, dtype=F64), ALPHA, SIGMA, LAM, T).item()
    mean, error = mean_cost(1.0, x0)
    assert abs(mean - value) < 4 * error + 2e-3 * value


@pytest.mark.parametrize("gain", [0.5, 1.6])
def test_any_other_control_costs_more(gain):
    """V + λ·KL: a control off by a factor costs more than the optimal one, by far more than the
    sampling error (common random numbers: the same noise for both)."""
    optimal, error = mean_cost(1.0, 1.5)
    other, _ = mean_cost(gain, 1.5)
    assert other - optimal > 10 * error


def test_loss_is_each_tasks_mean_over_its_own_paths():
    cost = torch.tensor([1.0, 10.0, 3.0, 30.0], dtype=F64)
    follows = torch.tensor([0, 1, 0, 1])
    loss, per_task = relative_entropy_loss(cost, follows, 2, torch.tensor(2.0, dtype=F64))
    torch.testing.assert_close(per_task, torch.tensor([1.0, 10.0], dtype=F64), rtol=0, atol=1e-15)
    assert loss.item() == pytest.approx(11.0, abs=1e-15)


def test_the_second_phase_corrects_a_wrong_control():
    """A network whose control is wrong (an untrained one: V = h, the final time's control at every
    time) trained by the relative-entropy phase only (1 residual step): its control error along its
    own paths falls from above 30 % to below 12 % in 150 steps (measured: 8.7 %)."""
    network, dynamics, noise, starts = brownian()
    untrained = control_error(network, dynamics, noise)
    config = TrainingConfig(steps=1, paths=64, dt=0.05, relative_entropy_steps=150, relative_entropy_paths=128, relative_entropy_lr=3e-3,
                            lr_final=1e-4, clip=100.0)
    history = ValueTrainer(network, dynamics, noise, None, starts, config).train()
    assert untrained > 0.3
    assert len(history.relative_entropy) == 150 and len(history.loss) == 151
    assert control_error(network, dynamics, noise) < 0.12


def test_a_run_killed_in_the_second_phase_resumes_to_the_same_network(tmp_path):
    config = TrainingConfig(steps=6, paths=16, reuse=2, dt=0.1, checkpoint_every=2, relative_entropy_steps=6, relative_entropy_paths=16)
    saved, history = kill_and_resume(config, tmp_path, kill_step=9)
    assert (saved["step"], saved["phase"]) == (8, 2)
    assert len(history.loss) == 12 and len(history.relative_entropy) == 6


@pytest.mark.parametrize("bad", [{"relative_entropy_steps": -1}, {"relative_entropy_steps": 1.5}, {"relative_entropy_paths": 0},
                                 {"relative_entropy_lr": 0.0}, {"relative_entropy_dt": 0.0}, {"relative_entropy_dt": -0.01}])
def test_bad_second_phase_settings_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        TrainingConfig(**bad)


def test_the_second_phase_runs_on_its_own_time_step(monkeypatch):
    """``relative_entropy_dt``: the closed loop on its grid (steps and start steps), the first phase on ``dt``."""
    from torch_lsoc.continuous.learned import _training

    seen = []

    def spy(*args, dt, n_steps, **kwargs):
        seen.append((dt, n_steps, int(args[5].max())))
        return closed_loop_costs(*args, dt=dt, n_steps=n_steps, **kwargs)

    monkeypatch.setattr(_training, "closed_loop_costs", spy)
    network, dynamics, noise, starts = brownian()
    config = TrainingConfig(steps=2, paths=16, dt=0.1, relative_entropy_steps=2, relative_entropy_paths=32, relative_entropy_dt=0.02)
    history = ValueTrainer(network, dynamics, noise, None, starts, config).train()
    assert [s[:2] for s in seen] == [(0.02, round(T / 0.02))] * 2
    assert max(s[2] for s in seen) > round(T / 0.1)  # start steps counted on the finer grid
    assert len(history.loss) == 4 and all(math.isfinite(v) for v in history.loss)


def test_a_second_phase_step_that_does_not_divide_the_window_is_refused():
    network, dynamics, noise, starts = brownian()
    config = TrainingConfig(steps=1, dt=0.1, relative_entropy_steps=1, relative_entropy_dt=0.03)
    with pytest.raises(ValueError, match="multiple of relative_entropy_dt = 0.03"):
        ValueTrainer(network, dynamics, noise, None, starts, config)
