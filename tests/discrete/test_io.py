import pytest
import torch

from torch_lsoc.discrete import KroneckerPassive, PassiveFactor, SolvedComponents, joint_control, solve

from ..archives import flip_a_bit
from .oracles import random_problem, random_stochastic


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


def _solved(max_iter=100_000):
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=1)
    return solve(KroneckerPassive(factors), q, boundary, h, method="fixed_point", max_iter=max_iter)


def test_metadata_the_safe_loader_refuses_is_refused_at_save_time(tmp_path):
    import pathlib

    import numpy as np

    sol = _solved()
    for metadata, where in (({"o": pathlib.Path("/x")}, r"metadata\['o'\] is a pathlib.PosixPath"),
                            ({"kappa": np.float64(100.0)}, r"metadata\['kappa'\] is a numpy.float64"),
                            ({"targets": [{1: np.int64(2)}]}, r"metadata\['targets'\]\[0\]\[1\] is a numpy.int64")):
        with pytest.raises(TypeError, match=where + ".*torch.load\\(weights_only=True\\) cannot read back"):
            SolvedComponents(sol.problem, sol.log_z, metadata).save(tmp_path / "c.pt")
    assert not list(tmp_path.iterdir())  # refused before anything was written


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda path: path.write_bytes(b""), "cannot be read as a torch_lsoc components file"),
        (lambda path: path.write_bytes(path.read_bytes()[:200]), "cannot be read as a torch_lsoc components file"),
        (lambda path: torch.save([1, 2], path), "is not a torch_lsoc components file"),
    ],
)
def test_empty_truncated_or_foreign_files_are_one_clear_error(tmp_path, damage, message):
    path = SolvedComponents.from_solution(_solved()).save(tmp_path / "c.pt")
    damage(path)
    with pytest.raises(ValueError, match=message):
        SolvedComponents.load(path)


def test_load_checks_log_z_against_its_problem(tmp_path):
    sol = _solved()
    for log_z, message in ((sol.log_z[:1], r"log_z must be \(F, \*S\) = \(2, 4, 5\) for its 2 tasks, got \(1, 4, 5\)"),
                           (sol.log_z.float(), "log_z is torch.float32 but its problem is torch.float64"),
                           (sol.log_z.index_fill(1, torch.tensor([2]), float("nan")), r"log_z is nan at state \(2, 0\) of task 0")):
        path = SolvedComponents(sol.problem, log_z).save(tmp_path / "c.pt")
        with pytest.raises(ValueError, match=message):
            SolvedComponents.load(path)


def test_unconverged_components_load_only_when_allowed(tmp_path):
    sol = _solved(max_iter=3)
    assert not sol.converged
    path = SolvedComponents.from_solution(sol, {"kind": "tasks"}).save(tmp_path / "c.pt")
    with pytest.raises(ValueError, match=r"solve did not converge \(3 iterations \(fixed_point\), error estimate"):
        SolvedComponents.load(path)
    loaded = SolvedComponents.load(path, allow_unconverged=True)
    assert not loaded.converged and loaded.metadata["kind"] == "tasks" and torch.equal(loaded.log_z, sol.log_z)
    assert SolvedComponents.load(SolvedComponents.from_solution(_solved()).save(tmp_path / "ok.pt")).converged


def test_mismatch_names_the_first_part_that_is_not_the_saved_problem():
    factors, q, boundary, h = random_problem((4, 5), n_tasks=2, seed=1)
    passive = KroneckerPassive(factors)
    saved = SolvedComponents.from_solution(solve(passive, q, boundary, h, lam=0.9), {"members": [1, 2]})
    assert saved.mismatch(passive, q, boundary, 0.9, h, members=(1, 2)) is None
    assert saved.mismatch(passive, q.float(), boundary, 0.9, h.float()) is None  # a float64 save used in float32
    other = KroneckerPassive([factors[0], torch.eye(5, dtype=torch.float64)])
    other_boundary = boundary.clone()
    other_boundary[-1, -1] = ~other_boundary[-1, -1]
    cases = {
        "members": dict(members=(2, 1)),
        "state_shape": dict(q=q[:, :4], boundary=boundary[:, :4]),
        "passive": dict(passive=other),
        "boundary": dict(boundary=other_boundary),
        "q": dict(q=q * (1 + 1e-5)),  # beyond the rtol of 1e-6
        "lam": dict(lam=1.0),
        "final_costs": dict(h=h.flip(0)),
    }
    for part, change in cases.items():
        args = {"passive": passive, "q": q, "boundary": boundary, "lam": 0.9, "h": h, "members": (1, 2), **change}
        assert saved.mismatch(**args) == part, part


def test_a_flipped_bit_is_refused_naming_the_member(tmp_path):
    # torch.load reads a stored member without checking its CRC-32: the file loaded as other numbers.
    path = SolvedComponents.from_solution(_solved()).save(tmp_path / "c.pt")
    member = flip_a_bit(path)
    with pytest.raises(ValueError, match=f"c.pt is corrupted: its member {member} fails its CRC-32 check"):
        SolvedComponents.load(path)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: {"factors": [{**f, "log_p": f["log_p"] + 1} for f in p["factors"]]}, "P must be row-stochastic: row 0 sums to 2.71828"),
        (lambda p: {"factors": [{**f, "successors": f["successors"] + 100} for f in p["factors"]]}, "successors must be int64 state indices"),
        (lambda p: {"factors": [{**f, "log_p": f["log_p"].float()} for f in p["factors"]]}, "q is torch.float64 on cpu, but P is torch.float32"),
        (lambda p: {"q": -p["q"]}, "q must be >= 0"),
        (lambda p: {"lam": -1.0}, "lam must be finite and positive"),
        (lambda p: {"boundary": p["boundary"].float()}, "its boundary must be a bool mask"),
        (lambda p: {"log_z_boundary": torch.zeros_like(p["log_z_boundary"])}, "must be -inf off the boundary"),
    ],
)
def test_a_saved_problem_the_solver_would_refuse_is_refused_on_load(tmp_path, change, message):
    # Loaded straight from the file's tensors, a non-stochastic factor gave a log gain 2.0 off, with no error.
    path = SolvedComponents.from_solution(_solved()).save(tmp_path / "c.pt")
    payload = torch.load(path, weights_only=True)
    torch.save({**payload, **change(payload)}, path)
    with pytest.raises(ValueError, match=f"c.pt holds an invalid problem \\(.*{message}"):
        SolvedComponents.load(path)


def test_mismatch_takes_any_p_that_solve_takes():
    # A plain (S, S) tensor, as solve takes it, raised AttributeError: 'Tensor' object has no attribute 'dense'.
    g = torch.Generator().manual_seed(4)
    P = random_stochastic(6, generator=g)
    q, boundary = torch.rand(6, generator=g, dtype=torch.float64), torch.arange(6) < 2
    saved = SolvedComponents.from_solution(solve(P, q, boundary, torch.zeros(1, 6, dtype=torch.float64)))
    assert saved.mismatch(P, q, boundary, 1.0) is None
    assert saved.mismatch(PassiveFactor(P), q, boundary, 1.0) is None
    assert saved.mismatch(P.flip(0), q, boundary, 1.0) == "passive"
