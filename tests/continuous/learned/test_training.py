"""Training a learned value: it learns a closed form, resumes exactly, and fails loudly."""

import math
from dataclasses import replace

import pytest
import torch

import torch_lsoc.continuous.learned._losses as losses
from torch_lsoc.continuous import ControlNoise, LinearSDE, QuadraticCost, QuadraticFinalCost
from torch_lsoc.continuous.learned import (
    BoxStarts,
    GaussianStarts,
    LearnedDesirability,
    MixedStarts,
    TrainingConfig,
    TrainingDiverged,
    ValueNetwork,
    ValueTrainer,
    read_checkpoint,
)

from ..oracles import F64, brownian_control

SIGMA, LAM, ALPHA, T = 1.0, 1.0, 1.0, 1.0


def brownian(n=1, dtype=F64, seed=0):
    torch.manual_seed(seed)
    dynamics = LinearSDE.brownian(n, dtype=dtype)
    noise = ControlNoise(torch.full((n,), SIGMA, dtype=dtype), LAM)
    network = ValueNetwork(QuadraticFinalCost(torch.zeros(1, n, dtype=dtype), ALPHA), lam=LAM, t_final=T, width=32, dtype=dtype)
    starts = GaussianStarts(torch.zeros(n, dtype=dtype), torch.ones(n, dtype=dtype), latest=0.9)
    return network, dynamics, noise, starts


def control_error(network, dynamics, noise, n=1, episodes=500, dt=0.02, seed=5):
    """Relative L2 error of the learned control against the closed form, along the learned policy's own paths."""
    g = torch.Generator().manual_seed(seed)
    model = LearnedDesirability(network, dynamics, noise)
    x = torch.randn(episodes, n, generator=g, dtype=network.dtype)
    num = den = 0.0
    for k in range(round(T / dt)):
        u = model.estimate(x, k * dt).control[0]
        exact = brownian_control(x, torch.zeros(n, dtype=x.dtype), ALPHA, SIGMA, LAM, T - k * dt)
        num, den = num + (u - exact).pow(2).sum().item(), den + exact.pow(2).sum().item()
        x = x + u * dt + SIGMA * math.sqrt(dt) * torch.randn(x.shape, generator=g, dtype=x.dtype)
    return math.sqrt(num / den)


def test_learns_the_brownian_control():
    """A short schedule on 1-D Brownian motion: 10 % bounds what 300 steps reach (longer schedules
    and the tighter targets are bench/learned.py's)."""
    network, dynamics, noise, starts = brownian()
    untrained = control_error(network, dynamics, noise)
    config = TrainingConfig(steps=300, paths=64, dt=0.05, lr=3e-3, lr_final=1e-4, clip=100.0)
    ValueTrainer(network, dynamics, noise, None, starts, config).train()
    assert untrained > 0.3
    assert control_error(network, dynamics, noise) < 0.10


def kill_and_resume(config: TrainingConfig, tmp_path, kill_step: int):
    """Train 2-D Brownian values once uninterrupted and once killed after ``kill_step`` steps, then
    resumed from the checkpoint into another initialisation; the resumed one must equal the
    uninterrupted one exactly. Returns the training state at the kill and the resumed history."""
    whole, dynamics, noise, starts = brownian(n=2)
    ValueTrainer(whole, dynamics, noise, None, starts, config, checkpoint=tmp_path / "whole.pt").train()

    class Killed(Exception):
        pass

    def kill(step, record):
        if step == kill_step:
            raise Killed

    part, *_ = brownian(n=2)
    with pytest.raises(Killed):
        ValueTrainer(part, dynamics, noise, None, starts, config, checkpoint=tmp_path / "part.pt", callback=kill).train()
    saved = read_checkpoint(tmp_path / "part.pt")["training"]
    fresh, *_ = brownian(n=2, seed=99)  # another initialisation: everything comes from the checkpoint
    history = ValueTrainer(fresh, dynamics, noise, None, starts, config, checkpoint=tmp_path / "part.pt").train()
    for (name, a), b in zip(whole.state_dict().items(), fresh.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    return saved, history


def test_a_killed_run_resumes_to_the_same_network(tmp_path):
    config = TrainingConfig(steps=12, paths=16, reuse=2, dt=0.1, checkpoint_every=4, restarts=0.5, restart_noise=0.1, exploration=0.2)
    saved, history = kill_and_resume(config, tmp_path, kill_step=9)
    assert saved["step"] == 8  # the last checkpoint before the kill
    assert len(history.loss) == 12


@pytest.mark.parametrize("exact_channels", [2, 0])
def test_a_killed_run_with_the_ito_correction_resumes_to_the_same_network(tmp_path, monkeypatch, exact_channels):
    """Both ways of forming the remainder, the probes' (0 exact channels) drawn from the saved stream."""
    monkeypatch.setattr(losses, "ITO_EXACT_CHANNELS", exact_channels)
    config = TrainingConfig(steps=8, paths=16, dt=0.1, checkpoint_every=2, ito_correction=True)
    saved, history = kill_and_resume(config, tmp_path, kill_step=5)
    assert saved["step"] == 4
    assert len(history.loss) == 8


@pytest.mark.parametrize("removed, changed", [(("ito_correction",), {"ito_correction": True}),
                                              (("relative_entropy_dt", "relative_entropy_chunk"), {"relative_entropy_dt": 0.05})])
def test_a_checkpoint_from_before_a_setting_resumes_as_its_old_behaviour(tmp_path, removed, changed):
    network, dynamics, noise, starts = brownian()
    path = tmp_path / "value.pt"
    config = TrainingConfig(steps=4, paths=8, dt=0.25)
    ValueTrainer(network, dynamics, noise, None, starts, config, checkpoint=path).train()
    payload = read_checkpoint(path)
    for key in removed:  # what a checkpoint written before the setting holds
        del payload["training"]["config"][key]
    torch.save(payload, path)
    assert ValueTrainer(network, dynamics, noise, None, starts, config, checkpoint=path).resume()
    with pytest.raises(ValueError, match=rf"another configuration \({next(iter(changed))} differ"):
        ValueTrainer(network, dynamics, noise, None, starts, replace(config, **changed), checkpoint=path).resume()


def network_of(architecture: dict, seed=0):
    torch.manual_seed(seed)
    return ValueNetwork(QuadraticFinalCost(torch.zeros(1, 1, dtype=F64), ALPHA), lam=LAM, t_final=T, dtype=F64, **{"width": 8, **architecture})


@pytest.mark.parametrize("changed", [{"activation": "tanh"}, {"final_blend": 0.3}, {"actuated_scale": 5.0}, {"width": 16}])
def test_a_checkpoint_of_another_architecture_is_refused_naming_it(tmp_path, changed):
    _, dynamics, noise, starts = brownian()
    path, config = tmp_path / "value.pt", TrainingConfig(steps=2, paths=8, dt=0.25)
    ValueTrainer(network_of({}), dynamics, noise, None, starts, config, checkpoint=path).train()
    other = network_of(changed, seed=1)
    before = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(ValueError, match=rf"holds another network \({next(iter(changed))}: "):
        ValueTrainer(other, dynamics, noise, None, starts, config, checkpoint=path).resume()
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())


def test_a_checkpoint_of_another_problem_leaves_the_network_as_it_was(tmp_path):
    network, dynamics, noise, starts = brownian()
    path, config = tmp_path / "value.pt", TrainingConfig(steps=2, paths=8, dt=0.25)
    ValueTrainer(network, dynamics, noise, None, starts, config, checkpoint=path).train()
    other, *_ = brownian(seed=1)
    before = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(ValueError, match="trained for another problem: its model noise σ"):
        ValueTrainer(other, dynamics, ControlNoise(torch.full((1,), 2.0, dtype=F64), LAM), None, starts, config, checkpoint=path).resume()
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())


def test_a_checkpoint_from_before_an_architecture_setting_resumes_as_its_default(tmp_path):
    _, dynamics, noise, starts = brownian()
    path, config = tmp_path / "value.pt", TrainingConfig(steps=2, paths=8, dt=0.25)
    ValueTrainer(network_of({}), dynamics, noise, None, starts, config, checkpoint=path).train()
    payload = read_checkpoint(path)
    for key in ("actuated", "actuated_scale", "final_blend", "quadratic_degree"):  # what the first checkpoints held: none of them
        del payload["architecture"][key]
    torch.save(payload, path)
    assert ValueTrainer(network_of({}), dynamics, noise, None, starts, config, checkpoint=path).resume()
    with pytest.raises(ValueError, match="final_blend: None when trained, 0.3 now"):
        ValueTrainer(network_of({"final_blend": 0.3}), dynamics, noise, None, starts, config, checkpoint=path).resume()


def test_a_checkpoint_is_never_half_written(tmp_path, monkeypatch):
    network, dynamics, noise, starts = brownian()
    path = tmp_path / "value.pt"
    trainer = ValueTrainer(network, dynamics, noise, None, starts, TrainingConfig(steps=4, paths=8, dt=0.25), checkpoint=path)
    trainer.train()
    good = path.read_bytes()

    def killed_mid_write(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt  # what SIGINT does in the middle of torch.save

    monkeypatch.setattr(torch, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        trainer.save()
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["value.pt"]  # no temporary file left behind


def test_a_non_finite_loss_stops_with_the_step_and_keeps_the_last_checkpoint(tmp_path):
    network, dynamics, noise, starts = brownian()

    class Exploding(QuadraticCost):
        calls = 0

        def __call__(self, x, t=0.0):
            Exploding.calls += 1
            value = super().__call__(x, t)
            return value * math.inf if Exploding.calls > 6 else value

    cost = Exploding(torch.eye(1, dtype=F64))
    config = TrainingConfig(steps=10, paths=8, dt=0.25, checkpoint_every=2)
    path = tmp_path / "value.pt"
    with pytest.raises(TrainingDiverged, match=r"non-finite at step \d+ .* keeps the last good state"):
        ValueTrainer(network, dynamics, noise, cost, starts, config, checkpoint=path).train()
    payload = read_checkpoint(path)
    assert all(bool(torch.isfinite(v).all()) for v in payload["state_dict"].values())


def test_bad_configurations_are_refused_before_work():
    network, dynamics, noise, starts = brownian()
    for kwargs, message in [({"steps": 0}, "steps must be a positive integer"), ({"loss": "l2"}, "loss must be one of"),
                            ({"reuse": 3, "checkpoint_every": 4}, "multiple of reuse"), ({"restarts": 1.0}, r"restarts must be in \[0, 1\)")]:
        with pytest.raises(ValueError, match=message):
            TrainingConfig(**kwargs)
    with pytest.raises(TypeError, match="ito_correction must be True or False"):
        TrainingConfig(ito_correction=1)
    with pytest.raises(ValueError, match="must be a positive multiple of dt"):
        ValueTrainer(network, dynamics, noise, None, starts, TrainingConfig(dt=0.3))
    with pytest.raises(ValueError, match="noise.lam = 2.0 differs"):
        ValueTrainer(network, dynamics, ControlNoise(torch.ones(1, dtype=F64), 2.0), None, starts, TrainingConfig())
    with pytest.raises(ValueError, match="per-channel values"):
        ValueTrainer(network, dynamics, noise, None, starts, TrainingConfig(exploration=(0.1, 0.2)))
    # Each of these trained into "non-finite loss ... lower lr or clip", or drew NaN restarts.
    for key, value in (("exploration", math.nan), ("exploration", math.inf), ("exploration", (0.1, -0.1)),
                       ("restart_noise", math.nan), ("restart_noise", -0.1)):
        with pytest.raises(ValueError, match=f"{key} must be finite and >= 0 on every channel"):
            TrainingConfig(**{key: value})


def test_start_times_beyond_the_final_time_are_refused_not_clamped():
    network, dynamics, noise, _ = brownian()
    late = GaussianStarts(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64), latest=5.0)
    with pytest.raises(ValueError, match=r"start times in \[.*\], outside \[0, t_f\] = \[0, 1\]"):
        ValueTrainer(network, dynamics, noise, None, late, TrainingConfig(steps=2, paths=8, dt=0.25)).train()


def test_a_trained_network_trained_further_keeps_its_normalisation():
    """normalised=True: the second training starts from the first one's function, normalisation
    and value scale (a refit would move the inputs' scale and so every weight's meaning)."""
    network, dynamics, noise, starts = brownian()
    config = TrainingConfig(steps=20, paths=64, dt=0.05)
    ValueTrainer(network, dynamics, noise, None, starts, config).train()
    buffers = {name: b.clone() for name, b in network.named_buffers()}
    narrow = GaussianStarts(torch.full((1,), 3.0, dtype=F64), torch.full((1,), 0.1, dtype=F64))  # unlike the first starts
    ValueTrainer(network, dynamics, noise, None, narrow, TrainingConfig(steps=4, paths=64, dt=0.05, seed=1), normalised=True).train()
    assert all(torch.equal(buffers[name], b) for name, b in network.named_buffers())
    fresh, *_ = brownian()
    ValueTrainer(fresh, dynamics, noise, None, narrow, TrainingConfig(steps=4, paths=64, dt=0.05, seed=1)).train()
    assert not torch.equal(dict(fresh.named_buffers())["x_mean"], buffers["x_mean"])  # what normalised=True avoids
    with pytest.raises(ValueError, match="normalised=True keeps"):
        ValueTrainer(network, dynamics, noise, None, narrow, config, normalised=True, value_scale=2.0)


def test_a_resume_under_other_start_distributions_is_refused_naming_them(tmp_path):
    # The configuration and the problem were checked, the starts not: a resume from another box
    # trained on a mixture of both silently.
    network, dynamics, noise, starts = brownian()
    path, config = tmp_path / "value.pt", TrainingConfig(steps=2, paths=8, dt=0.25)
    mixed = MixedStarts([starts, BoxStarts([-1.0], [1.0], dtype=F64)], weights=[0.5, 0.5])
    ValueTrainer(network, dynamics, noise, None, mixed, config, checkpoint=path).train()
    same = MixedStarts([GaussianStarts(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64), latest=0.9),
                        BoxStarts([-1.0], [1.0], dtype=F64)], weights=[1.0, 1.0])
    assert ValueTrainer(network, dynamics, noise, None, same, config, checkpoint=path).resume()
    other = MixedStarts([starts, BoxStarts([-1.0], [2.0], dtype=F64)], weights=[0.5, 0.5])
    with pytest.raises(ValueError, match=r"value.pt was trained with other starts \(parts\[1\].high differs\)"):
        ValueTrainer(network, dynamics, noise, None, other, config, checkpoint=path).resume()
    with pytest.raises(ValueError, match=r"trained with other closed_loop_starts \(kind differs\)"):
        ValueTrainer(network, dynamics, noise, None, mixed, config, checkpoint=path, closed_loop_starts=starts).resume()
    payload = read_checkpoint(path)
    del payload["training"]["distributions"]  # a checkpoint from before they were recorded
    torch.save(payload, path)
    assert ValueTrainer(network, dynamics, noise, None, other, config, checkpoint=path).resume()
