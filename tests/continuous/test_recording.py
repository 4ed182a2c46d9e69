"""Recordings: atomic save/load, time interpolation, exact replay, offline composition."""

import math
import os

import pytest
import torch

from torch_lsoc._compose import mixing_weights
from torch_lsoc._graph import AgentGraph
from torch_lsoc.continuous import (
    ComposedPolicy,
    ControlNoise,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticFinalCost,
    RecedingHorizonController,
    RecordedDesirability,
    TeamRecording,
    run_team,
)
from torch_lsoc.models import Unicycle

from ..archives import flip_a_bit
from .oracles import F64
from .team_fixtures import GRAPH, STARTS, TARGETS, controllers

DISTURBANCE = torch.tensor([0.05, 0.025], dtype=F64)


def synthetic(offset=0.0):
    times = torch.tensor([0.0, 1.0, 2.0], dtype=F64)
    controls = {1: torch.tensor([[0.0, 0.0], [2.0, 4.0], [2.0, 8.0]], dtype=F64) + offset}
    return TeamRecording(times, controls, {1: torch.tensor([-1.0, -2.0, -4.0], dtype=F64) - offset})


def test_linear_and_previous_interpolation_and_clamping():
    linear = RecordedDesirability([synthetic()], agent=1)
    e = linear.estimate(torch.zeros(3, 5, dtype=F64), 0.25)
    assert e.log_z.shape == (1, 3) and e.control.shape == (1, 3, 2)
    assert torch.allclose(e.control[0, 0], torch.tensor([0.5, 1.0], dtype=F64))
    assert torch.allclose(e.log_z[0, 0], torch.tensor(-1.25, dtype=F64))
    assert torch.allclose(linear.estimate(torch.zeros(5, dtype=F64), 1.5).control[0], torch.tensor([2.0, 6.0], dtype=F64))
    assert torch.allclose(linear.estimate(torch.zeros(5, dtype=F64), 9.0).control[0], torch.tensor([2.0, 8.0], dtype=F64))
    assert torch.allclose(linear.estimate(torch.zeros(5, dtype=F64), -1.0).control[0], torch.zeros(2, dtype=F64))
    previous = RecordedDesirability([synthetic()], agent=1, interpolation="previous")
    assert torch.allclose(previous.estimate(torch.zeros(5, dtype=F64), 1.9).control[0], torch.tensor([2.0, 4.0], dtype=F64))
    assert torch.allclose(previous.estimate(torch.zeros(5, dtype=F64), 2.0).control[0], torch.tensor([2.0, 8.0], dtype=F64))


def test_offline_composite_mixes_recordings_with_recorded_log_z():
    model = RecordedDesirability([synthetic(), synthetic(offset=1.0)], agent=1)
    lw = torch.log(torch.tensor([0.2, 0.8], dtype=F64))
    step = ComposedPolicy(model, lw).act(torch.zeros(5, dtype=F64), 1.0)
    log_z = torch.tensor([-2.0, -3.0], dtype=F64)
    W = mixing_weights(log_z, lw)
    expected = W[0] * torch.tensor([2.0, 4.0], dtype=F64) + W[1] * torch.tensor([3.0, 5.0], dtype=F64)
    assert torch.allclose(step.control, expected, rtol=1e-13)


def test_equal_log_z_mixes_with_the_kernel_weights_alone_at_every_time():
    lw = torch.log(torch.tensor([0.2, 0.8], dtype=F64))
    model = RecordedDesirability([synthetic(), synthetic(offset=1.0)], agent=1, desirability="equal")
    policy = ComposedPolicy(model, lw)
    for t, u0 in ((0.0, [0.0, 0.0]), (1.0, [2.0, 4.0]), (1.5, [2.0, 6.0])):
        expected = 0.2 * torch.tensor(u0, dtype=F64) + 0.8 * (torch.tensor(u0, dtype=F64) + 1.0)
        assert torch.allclose(policy.act(torch.zeros(5, dtype=F64), t).control, expected, rtol=1e-13)
    assert torch.equal(model.log_z, torch.zeros_like(model.log_z))
    with pytest.raises(ValueError, match="desirability must be 'recorded' or 'equal'"):
        RecordedDesirability([synthetic()], agent=1, desirability="kernel")


def test_save_load_roundtrip_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "component.pt"
    rec = synthetic()
    rec.save(path)
    again = TeamRecording.load(path)
    assert torch.equal(again.times, rec.times) and torch.equal(again.controls[1], rec.controls[1])
    assert os.listdir(tmp_path) == ["component.pt"]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600

    def broken_save(obj, fh):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        synthetic(offset=5.0).save(path)
    assert os.listdir(tmp_path) == ["component.pt"]  # no temporary file left behind
    monkeypatch.undo()
    assert torch.equal(TeamRecording.load(path).controls[1], rec.controls[1])  # old file intact


def test_replaying_a_recording_under_the_same_disturbance_reproduces_the_run(tmp_path):
    run = run_team(GRAPH, Unicycle(), controllers(TARGETS[:1], seed=0), STARTS, dt=0.1, n_steps=8,
                   disturbance=DISTURBANCE, generator=torch.Generator().manual_seed(7))
    run.recording(task="component 1").save(tmp_path / "c1.pt")
    rec = TeamRecording.load(tmp_path / "c1.pt")
    assert rec.meta == {"task": "component 1"}
    replay_policies = {a: ComposedPolicy(RecordedDesirability([rec], a), torch.zeros(1, dtype=F64)) for a in GRAPH.agents}
    replay = run_team(GRAPH, Unicycle(), replay_policies, STARTS, dt=0.1, n_steps=8, disturbance=DISTURBANCE,
                      generator=torch.Generator().manual_seed(7))
    assert torch.allclose(replay.states, run.states, rtol=1e-12, atol=1e-12)
    assert torch.allclose(replay.log_z, run.log_z, rtol=1e-12)


def test_recordings_must_share_times_and_agents():
    other = TeamRecording(torch.tensor([0.0, 0.5, 2.0], dtype=F64), synthetic().controls, synthetic().log_z)
    with pytest.raises(ValueError, match="other times"):
        RecordedDesirability([synthetic(), other], agent=1)
    with pytest.raises(ValueError, match="no subsystem of agent 2"):
        RecordedDesirability([synthetic()], agent=2)
    with pytest.raises(ValueError, match="strictly increasing"):
        TeamRecording(torch.tensor([0.0, 0.0, 1.0], dtype=F64), synthetic().controls, synthetic().log_z)


def test_each_episode_of_a_batched_run_replays_exactly_under_its_recorded_plant_noise(tmp_path):
    """Common random numbers: a recording carries the disturbance it was made under; replaying
    episode e open loop under it reproduces that episode to round-off (float64)."""
    x0 = STARTS.expand(3, *STARTS.shape).clone()
    run = run_team(GRAPH, Unicycle(), controllers(TARGETS[:1], seed=0), x0, dt=0.1, n_steps=6,
                   disturbance=DISTURBANCE, generator=torch.Generator().manual_seed(3))
    assert run.plant_noise.shape == (6, 3, GRAPH.n_agents, 2)
    for e in range(3):
        run.recording(episode=e).save(tmp_path / f"e{e}.pt")
        rec = TeamRecording.load(tmp_path / f"e{e}.pt")
        assert torch.equal(rec.plant_noise, run.plant_noise[:, e])
        policies = {a: ComposedPolicy(RecordedDesirability([rec], a), torch.zeros(1, dtype=F64)) for a in GRAPH.agents}
        replay = run_team(GRAPH, Unicycle(), policies, x0[e], dt=0.1, n_steps=6, disturbance=DISTURBANCE,
                          plant_noise=rec.plant_noise)
        assert torch.allclose(replay.states, run.states[:, e], rtol=1e-12, atol=1e-12)
        fresh = run_team(GRAPH, Unicycle(), policies, x0[e], dt=0.1, n_steps=6, disturbance=DISTURBANCE,
                         generator=torch.Generator().manual_seed(100 + e))
        assert not torch.allclose(fresh.states[-1], run.states[-1, e], atol=1e-6)  # the disturbance does move it


def test_plant_noise_is_checked():
    policies = {a: ComposedPolicy(RecordedDesirability([synthetic()], 1), torch.zeros(1, dtype=F64)) for a in (1,)}
    from torch_lsoc import AgentGraph

    graph = AgentGraph(1, [])
    x0 = torch.zeros(1, 4, dtype=F64)
    with pytest.raises(ValueError, match=r"plant_noise must have shape \(n_steps, \*E, N, nu_a\) = \(2, 1, 2\)"):
        run_team(graph, Unicycle(), policies, x0, dt=0.1, n_steps=2, disturbance=DISTURBANCE, plant_noise=torch.zeros(3, 1, 2, dtype=F64))
    with pytest.raises(TypeError, match="dtype mismatch"):
        run_team(graph, Unicycle(), policies, x0, dt=0.1, n_steps=2, disturbance=DISTURBANCE, plant_noise=torch.zeros(2, 1, 2))
    with pytest.raises(ValueError, match="plant_noise must be finite"):
        run_team(graph, Unicycle(), policies, x0, dt=0.1, n_steps=2, disturbance=DISTURBANCE,
                 plant_noise=torch.full((2, 1, 2), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match=r"plant_noise must be \(n, N, nu_a\)"):
        TeamRecording(synthetic().times, synthetic().controls, synthetic().log_z, plant_noise=torch.zeros(2, 1, 2, dtype=F64))


def test_stacked_recordings_replay_all_episodes_in_one_run_as_each_alone(tmp_path):
    """TeamRecording.stack + one batched run_team == one run per episode (float64, to round-off)."""
    x0 = STARTS.expand(3, *STARTS.shape).clone()
    run = run_team(GRAPH, Unicycle(), controllers(TARGETS[:1], seed=0), x0, dt=0.1, n_steps=6,
                   disturbance=DISTURBANCE, generator=torch.Generator().manual_seed(5))
    recs = [run.recording(episode=e, episode_index=e) for e in range(3)]
    stacked = TeamRecording.stack(recs)
    assert stacked.episodes == (3,) and stacked.meta == {"episodes": [{"episode_index": e} for e in range(3)]}
    stacked.save(tmp_path / "all.pt")
    stacked = TeamRecording.load(tmp_path / "all.pt")
    assert torch.equal(stacked.plant_noise, run.plant_noise)
    lw = torch.zeros(1, dtype=F64)
    batched = run_team(GRAPH, Unicycle(), {a: ComposedPolicy(RecordedDesirability([stacked], a), lw) for a in GRAPH.agents},
                       x0, dt=0.1, n_steps=6, disturbance=DISTURBANCE, plant_noise=stacked.plant_noise)
    for e, rec in enumerate(recs):
        alone = run_team(GRAPH, Unicycle(), {a: ComposedPolicy(RecordedDesirability([rec], a), lw) for a in GRAPH.agents},
                         x0[e], dt=0.1, n_steps=6, disturbance=DISTURBANCE, plant_noise=rec.plant_noise)
        assert torch.allclose(batched.states[:, e], alone.states, rtol=1e-12, atol=1e-12)
    assert torch.allclose(batched.states, run.states, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"episode dimensions E = \(3,\): x must be \(\*B, E, nx\)"):
        RecordedDesirability([stacked], 1).estimate(torch.zeros(2, 8, dtype=F64), 0.0)
    with pytest.raises(ValueError, match="already has episode dimensions"):
        TeamRecording.stack([stacked])


def test_kernel_weight_blend_of_recordings_under_their_disturbance_is_the_blend_of_their_runs():
    """Exact oracle for the kernel-weight offline composite: with linear dynamics, constant weights
    summing to one and the recordings' own disturbance, the composite's path is Σ_f w̃_f x^f(t)
    (to round-off); Theorem 2's recorded weights, which vary in time, are not."""
    from torch_lsoc.continuous import LinearSDE

    A = torch.zeros(4, 4, dtype=F64)
    A[0, 2] = A[1, 3] = 1.0
    double_integrator = LinearSDE(A, torch.eye(4, dtype=F64)[:, 2:])
    n, gen = 12, torch.Generator().manual_seed(11)
    times = torch.arange(n, dtype=F64) * 0.1
    plant_noise = torch.randn(n, GRAPH.n_agents, 2, generator=gen, dtype=F64)
    sizes = {a: 2 * len(m) for a, m in GRAPH.subsystems().items()}
    recordings = [
        TeamRecording(times, {a: torch.randn(n, k, generator=gen, dtype=F64) for a, k in sizes.items()},
                      {a: torch.randn(n, generator=gen, dtype=F64) * 3.0 for a in sizes}, plant_noise=plant_noise)
        for _ in range(2)
    ]
    x0 = torch.randn(GRAPH.n_agents, 4, generator=gen, dtype=F64)
    weights = torch.tensor([0.3, 0.7], dtype=F64)

    def fly(log_w, desirability="recorded"):
        policies = {a: ComposedPolicy(RecordedDesirability(recordings, a, desirability=desirability), log_w) for a in GRAPH.agents}
        return run_team(GRAPH, double_integrator, policies, x0, dt=0.1, n_steps=n, disturbance=DISTURBANCE,
                        plant_noise=plant_noise).states

    alone = [fly(torch.tensor([0.0, -torch.inf], dtype=F64)), fly(torch.tensor([-torch.inf, 0.0], dtype=F64))]
    blend = weights[0] * alone[0] + weights[1] * alone[1]
    torch.testing.assert_close(fly(weights.log(), desirability="equal"), blend, rtol=1e-12, atol=1e-12)
    assert (fly(weights.log()) - blend).abs().max() > 1e-3


def test_metadata_the_safe_loader_refuses_is_refused_at_save_time(tmp_path):
    import pathlib

    import numpy as np

    for meta, where in (({"out": pathlib.Path("/x")}, r"meta\['out'\] is a pathlib.PosixPath"),
                        ({"seed": np.float64(1.0)}, r"meta\['seed'\] is a numpy.float64")):
        recording = TeamRecording(synthetic().times, synthetic().controls, synthetic().log_z, meta=meta)
        with pytest.raises(TypeError, match=where + ".*torch.load\\(weights_only=True\\) cannot read back"):
            recording.save(tmp_path / "r.pt")
    assert not list(tmp_path.iterdir())


def test_mixed_dtypes_are_refused_in_one_line():
    times = torch.tensor([0.0, 1.0], dtype=F64)
    with pytest.raises(TypeError, match=r"controls\[1\] is torch.float32 on cpu but times is torch.float64"):
        TeamRecording(times, {1: torch.zeros(2, 2)}, {1: torch.zeros(2, dtype=F64)})
    single = TeamRecording(times.float(), {1: torch.zeros(2, 2)}, {1: torch.zeros(2)})
    double = TeamRecording(times, {1: torch.zeros(2, 2, dtype=F64)}, {1: torch.zeros(2, dtype=F64)})
    for build in (lambda: RecordedDesirability([double, single], agent=1), lambda: TeamRecording.stack([double, single])):
        with pytest.raises(TypeError, match="recording 1 is torch.float32 on cpu but recording 0 is torch.float64"):
            build()


def test_truncated_recording_is_one_clear_error(tmp_path):
    path = tmp_path / "r.pt"
    synthetic().save(path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match=f"{path} cannot be read as a team recording"):
        TeamRecording.load(path)


@pytest.mark.parametrize("interpolation", ["previous", "linear"])
def test_a_float32_replay_applies_every_steps_recorded_control(interpolation):
    # dt = 0.1 rounded to float32 and then multiplied lands an ulp off float32(n * 0.1) at many steps:
    # the recorded times and the times of the replay's control steps must be the same numbers.
    f32 = torch.float32
    sde = LinearSDE.brownian(1, dtype=f32)
    final = QuadraticFinalCost(torch.tensor([[3.0]], dtype=f32), weight=1.0)
    estimator = PathIntegralEstimator(sde, ControlNoise(torch.ones(1, dtype=f32)), final, horizon=5, dt=0.1, n_rollouts=64,
                                      generator=torch.Generator().manual_seed(0))
    graph, x0, disturbance = AgentGraph(1, []), torch.zeros(1, 1, dtype=f32), torch.tensor([0.1], dtype=f32)
    run = run_team(graph, sde, {1: RecedingHorizonController(estimator)}, x0, dt=0.1, n_steps=30, disturbance=disturbance,
                   generator=torch.Generator().manual_seed(3))
    assert torch.equal(run.times, torch.tensor([n * 0.1 for n in range(31)], dtype=torch.float64).to(f32))
    replay_policy = ComposedPolicy(RecordedDesirability([run.recording()], 1, interpolation=interpolation), torch.zeros(1, dtype=f32))
    replay = run_team(graph, sde, {1: replay_policy}, x0, dt=0.1, n_steps=30, disturbance=disturbance, plant_noise=run.plant_noise)
    assert torch.equal(replay.controls, run.controls)  # at a recorded time linear interpolation's weight is exactly 0
    assert torch.equal(replay.states, run.states)


def test_a_flipped_bit_in_a_recording_is_refused_naming_the_member(tmp_path):
    # torch.load reads a stored member without checking its CRC-32: the file loaded as other numbers.
    path = tmp_path / "r.pt"
    synthetic().save(path)
    member = flip_a_bit(path)
    with pytest.raises(ValueError, match=f"r.pt is corrupted: its member {member} fails its CRC-32 check"):
        TeamRecording.load(path)


def test_a_time_that_is_not_finite_is_refused():
    for interpolation in ("linear", "previous"):
        with pytest.raises(ValueError, match="t must be a finite time, got nan"):
            RecordedDesirability([synthetic()], agent=1, interpolation=interpolation).estimate(torch.zeros(5, dtype=F64), math.nan)
