"""Learned values on every available device (CPU always; CUDA where there is one): training,
controls and checkpoints stay on the network's device and agree with the CPU in float64."""

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, TeamDynamics
from torch_lsoc.continuous.learned import (
    BoxStarts,
    LearnedDesirability,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    actuated_coordinates,
    load_value_network,
)
from torch_lsoc.models import Unicycle

F64 = torch.float64


def problem(device):
    dynamics = TeamDynamics.replicate(Unicycle(), 2)
    noise = ControlNoise(torch.tensor([0.5, 0.2, 0.5, 0.2], dtype=F64, device=device), 0.3)
    final = DistanceFinalCost(torch.tensor([[[3.0, 2.0], [1.0, 4.0]], [[0.0, -2.0], [2.0, 2.0]]], dtype=F64, device=device), scale=4.0)
    return dynamics, noise, final


def trained(device, checkpoint):
    dynamics, noise, final = problem(device)
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.3, t_final=2.0, width=16, dtype=F64, device=device,
                           actuated=actuated_coordinates(dynamics, torch.ones(1, 8, dtype=F64, device=device)), actuated_scale=0.1)
    starts = BoxStarts([-1.0, -1.0, 0.0, -1.0] * 2, [4.0, 4.0, 1.0, 1.0] * 2, latest=1.5, dtype=F64, device=device)
    config = TrainingConfig(steps=6, paths=16, reuse=2, dt=0.25, exploration=0.2, restarts=0.5, restart_noise=0.1, checkpoint_every=2)
    history = ValueTrainer(network, dynamics, noise, None, starts, config, checkpoint=checkpoint).train()
    return network, history, (dynamics, noise, final)


def test_training_controls_and_checkpoints_on_each_device(device, tmp_path):
    network, history, (dynamics, noise, final) = trained(device, tmp_path / "net.pt")
    assert all(p.device.type == device.type for p in network.parameters()) and len(history.loss) == 6
    x = torch.rand(5, 8, dtype=F64, device=device) * 3
    estimate = LearnedDesirability(network, dynamics, noise).estimate(x, 0.5)
    assert estimate.control.device.type == device.type and estimate.control.shape == (2, 5, 4)
    loaded = load_value_network(tmp_path / "net.pt", final, dynamics=dynamics, noise=noise, running_cost=None, device=device)
    torch.testing.assert_close(loaded.value(x, 0.5), network.value(x, 0.5), rtol=0, atol=0)
    if device.type != "cpu":  # the same network on the CPU gives the same values (float64, the device's own rounding)
        cpu = trained(torch.device("cpu"), tmp_path / "cpu.pt")[0]
        torch.testing.assert_close(cpu.value(x.cpu(), 0.5), network.value(x, 0.5).cpu(), rtol=1e-6, atol=1e-6)


def test_inputs_on_another_device_or_dtype_are_refused(tmp_path):
    network = trained(torch.device("cpu"), None)[0]
    with pytest.raises(TypeError, match="float32"):
        network.value(torch.zeros(3, 8), 0.5)
