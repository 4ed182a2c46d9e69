"""Checkpoints: a network saved and loaded back is the same function; a checkpoint of another problem is refused, naming what differs."""

import zipfile

import pytest
import torch

from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, LinearSDE
from torch_lsoc.continuous.learned import ValueNetwork, load_value_network, read_checkpoint, save_checkpoint

F64 = torch.float64


def problem(lam=0.4, sigma=0.5, dtype=F64):
    final = DistanceFinalCost(torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]], dtype=dtype), scale=2.0, nx_member=2)
    return LinearSDE.brownian(2, dtype=dtype), ControlNoise(torch.full((2,), sigma, dtype=dtype), lam), final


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


def flip_a_weight_bit(path, member: str):
    """Flip one exponent bit of the first number stored in the archive's member ``member``."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    header = info.header_offset  # the local header: 30 bytes, then the name and the extra field
    data = header + 30 + int.from_bytes(raw[header + 26: header + 28], "little") + int.from_bytes(raw[header + 28: header + 30], "little")
    raw[data + 7] ^= 0x10
    path.write_bytes(raw)


def test_a_corrupted_weight_is_refused_naming_the_member(tmp_path):
    dynamics, noise, final = problem()
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64)
    with torch.no_grad():
        for p in network.parameters():
            p.normal_()
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=None)
    with zipfile.ZipFile(path) as archive:
        member = next(n for n in archive.namelist() if "/data/" in n and archive.getinfo(n).file_size >= 8 * 8 * 8)  # a hidden weight
    flip_a_weight_bit(path, member)
    with pytest.raises(ValueError, match=rf"net.pt is corrupted: its member {member} fails its CRC-32 check"):
        load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None)


def test_a_truncated_checkpoint_is_refused_naming_the_file(tmp_path):
    dynamics, noise, final = problem()
    path = save_checkpoint(tmp_path / "net.pt", ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64), dynamics=dynamics,
                           noise=noise, running_cost=None)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="net.pt is not a readable checkpoint"):
        read_checkpoint(path)


def test_a_problem_in_another_dtype_is_refused_naming_both_or_loaded_cast(tmp_path):
    dynamics, noise, final = problem()
    torch.manual_seed(0)
    network = ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=None)
    dynamics32, noise32, final32 = problem(dtype=torch.float32)
    with pytest.raises(TypeError, match=r"holds a torch.float64 network.*network is torch.float64 but final_cost is torch.float32"):
        load_value_network(path, final32, dynamics=dynamics32, noise=noise32, running_cost=None)
    loaded = load_value_network(path, final32, dynamics=dynamics32, noise=noise32, running_cost=None, dtype=torch.float32)
    x = torch.randn(5, 2, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert loaded.dtype == torch.float32
    # The weights rounded to float32 and the value computed in it: float32 round-off of a value of order 1.
    torch.testing.assert_close(loaded.value(x.float(), 1.2).double(), network.value(x, 1.2), rtol=1e-5, atol=1e-5)


def test_a_checkpoint_of_another_final_time_is_refused_when_the_final_time_is_given(tmp_path):
    # The checkpoint's own t_f was taken: a value of another final time loaded as this problem's.
    dynamics, noise, final = problem()
    network = ValueNetwork(final, lam=0.4, t_final=3.0, width=8, dtype=F64)
    path = save_checkpoint(tmp_path / "net.pt", network, dynamics=dynamics, noise=noise, running_cost=None)
    assert load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None, t_final=3.0).t_final == 3.0
    with pytest.raises(ValueError, match="was trained for another problem: its t_final is 3, the configured one 20"):
        load_value_network(path, final, dynamics=dynamics, noise=noise, running_cost=None, t_final=20.0)
