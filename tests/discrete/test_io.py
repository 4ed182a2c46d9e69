import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, SolvedComponents, joint_control, solve

from .oracles import random_problem


def test_save_load_round_trip(tmp_path):
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=1)
    sol = solve(KroneckerPassive(factors), q, boundary, h, lam=0.9)
    path = SolvedComponents(sol.problem, sol.log_z, {"targets": [[1, 2], [3, 4]]}).save(tmp_path / "sub" / "c.pt")
    loaded = SolvedComponents.load(path)
    assert torch.equal(loaded.log_z, sol.log_z) and loaded.metadata == {"targets": [[1, 2], [3, 4]]}
    assert loaded.problem.lam == 0.9 and torch.equal(loaded.problem.boundary, boundary)
    states = torch.tensor([[0, 0], [3, 4]])
    # The loaded operator drives the same controls: compose later without solving again.
    torch.testing.assert_close(joint_control(loaded.log_z, loaded.problem.passive, states).log_prob, joint_control(sol.log_z, sol.problem.passive, states).log_prob)
    assert [p.name for p in path.parent.iterdir()] == ["c.pt"]  # no temporary left behind


def test_failed_save_keeps_previous_file(tmp_path, monkeypatch):
    factors, q, boundary, h = random_problem((3,), n_tasks=1, seed=2)
    sol = solve(factors[0], q, boundary, h)
    path = SolvedComponents(sol.problem, sol.log_z).save(tmp_path / "c.pt")
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        SolvedComponents(sol.problem, sol.log_z + 1).save(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["c.pt"]


def test_load_rejects_foreign_file(tmp_path):
    torch.save({"format": "something else"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a torch_lsoc components file"):
        SolvedComponents.load(tmp_path / "x.pt")
