"""Solved components on disk: saved by the study's hook, loaded back checked, and refused when they do not belong."""

import shutil
from dataclasses import replace

import pytest
import torch

from torch_lsoc.studies import (
    KINDS,
    ComponentsMismatch,
    StudyHooks,
    component_path,
    discrete_study,
    load_components,
    save_components,
)

from .test_discrete import problem


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """The study's components and basis, saved as they are solved: ``(folder, result)``."""
    folder = tmp_path_factory.mktemp("components")
    p = problem()

    class Save(StudyHooks):
        def components_solved(self, solved, basis):
            save_components(p, folder, solved, basis)

    result = discrete_study(p, episodes=5, max_steps=10, generator=torch.Generator().manual_seed(0), hooks=Save(), progress=False)
    return folder, result


def test_what_is_saved_loads_back_the_same_with_its_kind_and_problem(saved):
    folder, result = saved
    loaded = load_components(problem(), folder)
    assert sorted(loaded) == [(1, False), (1, True), (2, False), (2, True)]
    for j in (1, 2):
        assert torch.equal(loaded[j, False].log_z, result.solved[j].log_z)
        assert torch.equal(loaded[j, True].log_z, result.solved_basis[j].log_z)
        for is_basis in (False, True):
            meta = loaded[j, is_basis].metadata
            assert meta["kind"] == KINDS[is_basis] and meta["members"] == list(problem().team.subsystems[j].members)
            assert loaded[j, is_basis].converged and meta["kappa"] == 20.0


def test_another_problem_a_swapped_file_and_a_missing_file_are_refused(saved, tmp_path):
    folder, _ = saved
    with pytest.raises(ComponentsMismatch, match="tasks_subsystem_1.pt solves another problem: its final_costs differs") as err:
        load_components(replace(problem(), kappa=30.0), folder)
    assert err.value.part == "final_costs"
    with pytest.raises(ComponentsMismatch, match="its lam differs"):
        load_components(replace(problem(), lam=2.0), folder)
    swapped = tmp_path / "swapped"
    shutil.copytree(folder, swapped)
    shutil.copy(component_path(folder, 2, True), component_path(swapped, 2, False))
    with pytest.raises(ValueError, match=r"holds 'boundary basis' components where 'tasks' ones belong"):
        load_components(problem(), swapped)
    component_path(swapped, 2, True).unlink()
    shutil.copy(component_path(folder, 2, False), component_path(swapped, 2, False))
    with pytest.raises(FileNotFoundError, match="basis_subsystem_2.pt not found"):
        load_components(problem(), swapped)
