"""The same computation in float32 and float64 (and on every device against the CPU): policy,
evaluation, simulation, basis and recording agree to float32's precision.

float32 keeps ~7 digits; a fixed-point solve accumulates its rounding over tens of sweeps, so the
float32 results are compared relative to ``1 + |x|`` at 1e-4 (measured worst here: 6.9e-6, the
control probabilities; a recording, cast once, 4.3e-8).
"""

import pytest
import torch

from torch_lsoc import continuous, discrete
from torch_lsoc.continuous import ComposedPolicy, RecordedDesirability, TeamRecording
from torch_lsoc.discrete import (
    KroneckerPassive,
    SubsystemPolicy,
    compose_basis,
    evaluate_policy,
    joint_control,
    solve,
    solve_basis,
)
from torch_lsoc.models import Unicycle

from .conftest import DEVICES
from .continuous.team_fixtures import GRAPH, STARTS, TARGETS, controllers
from .discrete.oracles import random_problem

F32, F64 = torch.float32, torch.float64
F32_RTOL = 1e-4


def close(a, b, rtol):
    """``|a - b| <= rtol (1 + |b|)`` where ``b`` is finite, and the same -inf pattern."""
    a, b = a.double().cpu(), b.double().cpu()
    assert torch.equal(torch.isfinite(a), torch.isfinite(b))
    finite = torch.isfinite(b)
    assert bool(((a - b).abs()[finite] <= rtol * (1 + b.abs()[finite])).all()), float(((a - b).abs() / (1 + b.abs()))[finite].max())


def discrete_pipeline(dtype, device):
    """Solve, control, evaluate, compose a basis and simulate one small two-agent subsystem."""
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=3)
    factors = [f.to(dtype=dtype, device=device) for f in factors]
    q, h, boundary = q.to(dtype=dtype, device=device), h.to(dtype=dtype, device=device), boundary.to(device)
    passive = KroneckerPassive(factors)
    log_z = solve(passive, q, boundary, h, lam=0.8).log_z
    states = torch.tensor([[0, 1], [3, 4], [2, 2]], device=device)
    log_prob = joint_control(log_z, passive, states).log_prob
    value = evaluate_policy(log_z[:1], passive, q, boundary, h[:1], 0.8).value
    basis = solve_basis(passive, q, boundary, 0.8).log_z
    composed = compose_basis(basis, h[1], boundary, 0.8)
    members = (1, 2)
    policies = {j: SubsystemPolicy(j, members, passive, q, boundary, log_z[0], h[0]) for j in members}
    cells = boundary.reshape(-1).nonzero()[0].item()
    target = torch.tensor([cells // 5, cells % 5], device=device)
    episodes = discrete.run_team(policies, torch.tensor([3, 2], device=device), target, episodes=20, max_steps=15,
                                 lam=0.8, generator=torch.Generator(device=device).manual_seed(0))
    return {"log_z": log_z, "log_prob": log_prob, "value": value, "composed": composed, "costs": episodes.total_costs}, episodes


def test_the_discrete_half_in_float32_agrees_with_float64():
    wide, wide_episodes = discrete_pipeline(F64, "cpu")
    narrow, narrow_episodes = discrete_pipeline(F32, "cpu")
    for key in wide:
        assert narrow[key].dtype == F32, key
        close(narrow[key], wide[key], F32_RTOL)
    assert torch.equal(narrow_episodes.states, wide_episodes.states)  # the same draws, the same moves


@pytest.mark.parametrize("device", [d for d in DEVICES if d != "cpu"] or [pytest.param("cuda", marks=pytest.mark.skip("no GPU"))])
def test_the_discrete_half_on_another_device_agrees_with_the_cpu(device):
    on_cpu, _ = discrete_pipeline(F64, "cpu")
    there, _ = discrete_pipeline(F64, device)
    for key in ("log_z", "log_prob", "value", "composed"):  # (simulation draws another device's stream)
        close(there[key], on_cpu[key], 1e-10)


def recorded_step(dtype):
    """One component run of the tiny team recorded, and the recording driving a step of its own."""
    run = continuous.run_team(GRAPH, Unicycle(), controllers(TARGETS, seed=0, n_rollouts=16, horizon=3),
                              STARTS.expand(2, 3, 4).clone(), dt=0.1, n_steps=3,
                              disturbance=torch.tensor([0.05, 0.025], dtype=F64), generator=torch.Generator().manual_seed(1))
    r = run.recording(episode=0)
    recording = TeamRecording(r.times.to(dtype), {a: c.to(dtype) for a, c in r.controls.items()},
                              {a: v.to(dtype) for a, v in r.log_z.items()}, r.meta, r.plant_noise.to(dtype))
    model = RecordedDesirability([recording], 2, desirability="recorded")
    x = run.subsystem_states(2)[1, 0].to(dtype)
    return model.estimate(x, 0.1), ComposedPolicy(model, torch.zeros(1, dtype=dtype)).act(x, 0.1).control


def test_a_recording_replays_alike_in_float32_and_float64():
    (e64, u64), (e32, u32) = recorded_step(F64), recorded_step(F32)
    assert e32.log_z.dtype == u32.dtype == F32
    close(e32.log_z, e64.log_z, 1e-6)  # the recording is cast once: no accumulation
    close(u32, u64, 1e-6)
