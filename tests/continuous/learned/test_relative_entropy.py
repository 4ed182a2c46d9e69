"""The relative-entropy loss: the closed loop's expected cost, minimised by the optimal control."""

import math
from dataclasses import replace

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticCost, QuadraticFinalCost
from torch_lsoc.continuous.learned import (
    GaussianStarts,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    closed_loop_costs,
    read_checkpoint,
    relative_entropy_loss,
)

from ..oracles import F64, brownian_log_z
from .test_training import ALPHA, LAM, SIGMA, T, brownian, control_error, kill_and_resume


class ExactBrownianValue:
    """The closed-form value of 1-D Brownian motion with ``h = α x²/2``, with its control scaled by
    ``gain`` (1: optimal), in the interface the loss uses."""

    lam, n_tasks = LAM, 1

    def __init__(self, gain: float = 1.0):
        self.gain = gain
        self.final_cost = QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), ALPHA)

    def value_and_grad_unchecked(self, x, t, params=None, heads=None):  # one task: heads chooses nothing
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
                                 {"relative_entropy_lr": 0.0}, {"relative_entropy_dt": 0.0}, {"relative_entropy_dt": -0.01},
                                 {"relative_entropy_chunk": 0}, {"relative_entropy_chunk": 2.5}])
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


def test_the_log_variance_loss_cannot_be_chunked():
    with pytest.raises(ValueError, match="relative_entropy_chunk needs the 'path' or 'one_step' loss"):
        TrainingConfig(loss="log_variance", relative_entropy_chunk=8)


def two_goal_trainer(chunk, own_paths=True, loss="path"):
    """Two heads (goals ±(1, 0.5)) on 2-D Brownian motion with a running cost, float64, start times
    spread over [0, 0.9 T], the Itô correction formed exactly (2 channels): no draw depends on the chunks."""
    torch.manual_seed(0)
    dynamics = LinearSDE.brownian(2, dtype=F64)
    noise = ControlNoise(torch.full((2,), SIGMA, dtype=F64), LAM)
    goals = torch.tensor([[1.0, 0.5], [-1.0, -0.5]], dtype=F64)
    network = ValueNetwork(QuadraticFinalCost(goals, ALPHA), lam=LAM, t_final=T, width=16, dtype=F64)
    with torch.no_grad():  # a non-zero head, so that the control depends on the weights everywhere
        network.mlp.head.weight.normal_(0.0, 0.3)
    starts = GaussianStarts(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64), latest=0.9)
    config = TrainingConfig(steps=1, paths=16, dt=0.05, ito_correction=True, own_paths=own_paths, loss=loss, relative_entropy_steps=1,
                            relative_entropy_paths=30, relative_entropy_chunk=chunk)
    trainer = ValueTrainer(network, dynamics, noise, QuadraticCost(0.5 * torch.eye(2, dtype=F64)), starts, config)
    trainer.fit_normalisation()
    return trainer


@pytest.mark.parametrize("own_paths, loss", [(True, "path"), (False, "path"), (True, "one_step")])
def test_a_chunked_second_phase_step_is_the_whole_batchs(own_paths, loss):
    """30 paths in chunks of 7 (the last of 2): the same loss, parts and gradient as in one piece, to
    float64 rounding (each chunk's sums are divided by the whole batch's path and step counts)."""
    whole, chunked = two_goal_trainer(None, own_paths, loss), two_goal_trainer(7, own_paths, loss)
    results = []
    for trainer in (whole, chunked):
        trainer.network.zero_grad(set_to_none=True)
        loss_value, residual, per_task = trainer.closed_loop()
        grads = [p.grad.clone() for p in trainer.network.parameters() if p.grad is not None]
        results.append((loss_value, residual, per_task, trainer.history.relative_entropy[-1], grads))
    (loss_a, res_a, task_a, ent_a, grads_a), (loss_b, res_b, task_b, ent_b, grads_b) = results
    assert res_a.item() > 0 and ent_a > 0 and len(grads_a) == len(grads_b) > 0
    for a, b in [(loss_a, loss_b), (res_a, res_b), (task_a, task_b)]:
        torch.testing.assert_close(b, a, rtol=1e-12, atol=0)
    assert ent_b == pytest.approx(ent_a, rel=1e-12)
    for a, b in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-14)


def test_a_run_resumes_with_another_chunk_size(tmp_path):
    """The chunk size sets memory, not training: a run killed in the second phase with chunks resumes
    without them, and ends where the run without them ends (float64 rounding apart)."""
    config = TrainingConfig(steps=2, paths=16, dt=0.1, checkpoint_every=1, relative_entropy_steps=4, relative_entropy_paths=24)
    network, dynamics, noise, starts = brownian(n=2)
    ValueTrainer(network, dynamics, noise, None, starts, config).train()

    class Killed(Exception):
        pass

    def kill(step, record):
        if step == 5:
            raise Killed

    part, *_ = brownian(n=2)
    chunked = replace(config, relative_entropy_chunk=5)
    with pytest.raises(Killed):
        ValueTrainer(part, dynamics, noise, None, starts, chunked, checkpoint=tmp_path / "part.pt", callback=kill).train()
    assert read_checkpoint(tmp_path / "part.pt")["training"]["step"] == 4
    ValueTrainer(part, dynamics, noise, None, starts, config, checkpoint=tmp_path / "part.pt").train()
    for (name, a), b in zip(network.state_dict().items(), part.state_dict().values(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12, msg=name)


class LinearFeedback:
    """``u = −K_k x`` on the damped oscillator (gains ``K (N, 1, 2)`` on the grid of ``dt``), in the
    interface the closed loop calls: ``∇V = B R K x`` (``R = λ/σ² = 1``)."""

    lam, n_tasks = 1.0, 1

    def __init__(self, gains, dt, riccati):
        self.gains, self.dt, self.riccati = gains, dt, riccati

    def value_and_grad_unchecked(self, x, t, params=None, heads=None):  # one task: heads chooses nothing
        k = round(float(t) / self.dt)
        u = x @ self.gains[k].T  # (B, 1)
        return x.new_zeros(1, x.shape[0]), torch.cat([torch.zeros_like(u), u], -1).unsqueeze(0)

    def final_value(self, x, params=None):
        return self.riccati.final_value(x)


def euler_chain(riccati, dt):
    """The Euler chain of the oscillator on ``dt`` (the second phase's objective) from ``x0 ~ N(0, I)``:
    its optimal gains (the discrete Riccati recursion), the continuous optimum's ``R⁻¹BᵀP(t_k)``, and
    the exact expected cost of a gain sequence (its state covariance propagated step by step)."""
    A, B, Qf = (torch.tensor(m, dtype=F64) for m in (riccati.A, riccati.B, riccati.Qf))
    Q, n = torch.eye(2, dtype=F64), round(riccati.t_final / dt)
    Phi, G = torch.eye(2, dtype=F64) + A * dt, B * dt
    P, discrete = Qf, [None] * n
    for k in reversed(range(n)):
        K = torch.linalg.solve(dt + G.T @ P @ G, G.T @ P @ Phi)
        discrete[k] = K
        P = Q * dt + Phi.T @ P @ Phi - Phi.T @ P @ G @ K
    continuous = B.T @ riccati._pc(torch.arange(n, dtype=F64) * dt)[0]  # (N, 1, 2)

    def cost(gains):
        S, total = torch.eye(2, dtype=F64), 0.0
        for K in gains:
            total += 0.5 * torch.trace((Q + K.T @ K) @ S).item() * dt
            M = Phi - G @ K
            S = M @ S @ M.T + dt * B @ B.T
        return total + 0.5 * torch.trace(Qf @ S).item()

    return torch.stack(discrete), continuous, cost


def gain_distance(a, b, riccati, dt):
    """Relative L2 distance of two gain sequences' controls along the chain under ``a``."""
    A, B = torch.tensor(riccati.A, dtype=F64), torch.tensor(riccati.B, dtype=F64)
    S, num, den = torch.eye(2, dtype=F64), 0.0, 0.0
    for Ka, Kb in zip(a, b, strict=True):
        num, den = num + torch.trace((Ka - Kb) @ S @ (Ka - Kb).T).item(), den + torch.trace(Kb @ S @ Kb.T).item()
        M = torch.eye(2, dtype=F64) + (A - B @ Ka) * dt
        S = M @ S @ M.T + dt * B @ B.T
    return math.sqrt(num / den)


def test_the_second_phase_minimises_the_euler_chains_cost_whose_optimum_is_off_by_order_dt():
    """On the damped oscillator the closed loop's mean cost (20 000 paths, common noise) under the Euler
    chain's own optimal gains and under the continuous optimum's equals the exact expected cost of each
    (covariance recursion) to 4 standard errors; the chain's optimum costs less on the chain, and it
    is 5.5 % off the continuous control at dt = 0.05, half that at dt = 0.025 (first order)."""
    from .test_quadrature import RiccatiValue

    riccati, dt, paths = RiccatiValue(), 0.05, 20_000
    discrete, continuous, exact_cost = euler_chain(riccati, dt)
    costs = []
    for gains in (discrete, continuous):
        g = torch.Generator().manual_seed(11)
        x0 = torch.randn(paths, 2, generator=g, dtype=F64)
        cost, _ = closed_loop_costs(LinearFeedback(gains, dt, riccati), riccati.dynamics, riccati.noise, riccati.running, x0,
                                    torch.zeros(paths, dtype=torch.long), dt=dt, n_steps=len(gains), params=None,
                                    follows=torch.zeros(paths, dtype=torch.long), generator=g)
        costs.append(cost)
        assert abs(cost.mean().item() - exact_cost(gains)) < 4 * cost.std().item() / math.sqrt(paths)
    gap = costs[1] - costs[0]
    exact_gap = exact_cost(continuous) - exact_cost(discrete)
    assert exact_gap > 0
    assert abs(gap.mean().item() - exact_gap) < 4 * gap.std().item() / math.sqrt(paths)
    coarse = gain_distance(discrete, continuous, riccati, dt)
    fine = gain_distance(*euler_chain(riccati, dt / 2)[:2], riccati, dt / 2)
    assert 0.05 < coarse < 0.06 and 1.9 < coarse / fine < 2.1
