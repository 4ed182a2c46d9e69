"""Checkpoints: a network saved and loaded back is the same function; a checkpoint of another problem is refused, naming what differs."""

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, LinearSDE
from torch_lsoc.continuous.learned import ValueNetwork, load_value_network, read_checkpoint, save_checkpoint

F64 = torch.float64


def problem(lam=0.4, sigma=0.5):
    final = DistanceFinalCost(torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]], dtype=F64), scale=2.0, nx_member=2)
    return LinearSDE.brownian(2, dtype=F64), ControlNoise(torch.full((2,), sigma, dtype=F64), lam), final


def test_a_saved_network_loads_back_as_the_same_function(tmp_path):
    dynamics, noise, final = problem()
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=None)
    loaded = load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None)
    x = torch.randn(5, 2, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert torch.equal(loaded.value(x, 1.2), network.value(x, 1.2))
    assert read_checkpoint(path)["kind"] == "ValueNetwork"


@pytest.mark.parametrize(("change", "message"), [({"lam": 0.5}, "λ"), ({"sigma": 0.6}, "model noise σ")])
def test_a_checkpoint_of_another_problem_is_refused_naming_what_differs(tmp_path, change, message):
    dynamics, noise, final = problem()
    network = ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=None)
    other_dynamics, other_noise, _ = problem(**change)
    with pytest.raises(ValueError, match=f"was trained for another problem: its {message}"):
        load_value_network(path, final, dynamics=other_dynamics, noise=other_noise, running_cost=None)


def test_a_file_that_is_no_checkpoint_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        read_checkpoint(tmp_path / "missing.pt")
