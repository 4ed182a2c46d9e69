"""The discrete study's solved components on disk: one file per subsystem and kind, checked on load.

``folder/tasks_subsystem_<j>.pt`` holds subsystem ``j``'s ``F`` component solutions and
``folder/basis_subsystem_<j>.pt`` its boundary basis, each a
:class:`~torch_lsoc.discrete.SolvedComponents` with the members, ``κ`` and targets in its metadata.
Loading checks each file is readable, of its kind, and solves the given problem.
"""

from __future__ import annotations

from pathlib import Path

from ..discrete import Solution, SolvedComponents
from ._discrete import DiscreteProblem

KINDS = {False: "tasks", True: "boundary basis"}  # a file's metadata["kind"], by is_basis


class ComponentsMismatch(ValueError):
    """A saved file solves another problem: ``part`` (see :meth:`SolvedComponents.mismatch`) differs."""

    def __init__(self, path: Path, part: str):
        super().__init__(f"{path} solves another problem: its {part} differs")
        self.path, self.part = path, part


def component_path(folder: Path, central: int, basis: bool) -> Path:
    """Subsystem ``central``'s component (``basis=False``) or boundary-basis file in ``folder``."""
    return Path(folder) / f"{'basis' if basis else 'tasks'}_subsystem_{central}.pt"


def save_components(problem: DiscreteProblem, folder: Path, solved: dict[int, Solution], basis: dict[int, Solution]) -> None:
    """Every subsystem's component and basis solutions (atomically), their convergence in the metadata."""
    targets = [{a: list(c[a]) for a in c} for c in problem.components]
    for j, sub in problem.team.subsystems.items():
        meta = {"members": list(sub.members), "kappa": problem.kappa, "targets": targets}
        for is_basis, solution in ((False, solved[j]), (True, basis[j])):
            info = {**meta, "kind": KINDS[is_basis], "converged": bool(solution.converged)}
            SolvedComponents.from_solution(solution, info).save(component_path(folder, j, is_basis))


def load_components(problem: DiscreteProblem, folder: Path) -> dict[tuple[int, bool], SolvedComponents]:
    """``{(central, is_basis): saved}`` from ``folder``, unconverged ones included (their ``converged`` says).

    Raises ``FileNotFoundError`` for a missing file, ``ValueError`` for one that cannot be read or
    holds the other kind, and :class:`ComponentsMismatch` for one of another problem (its
    component final costs included).
    """
    h_components = problem.component_final_costs()
    out = {}
    for j, sub in problem.team.subsystems.items():
        for is_basis in (False, True):
            path = component_path(folder, j, is_basis)
            if not path.exists():
                raise FileNotFoundError(f"{path} not found")
            saved = SolvedComponents.load(path, map_location=sub.q.device, allow_unconverged=True)
            kind = saved.metadata.get("kind") if isinstance(saved.metadata, dict) else None
            if kind != KINDS[is_basis]:
                raise ValueError(f"{path} holds {kind!r} components where {KINDS[is_basis]!r} ones belong (files swapped or "
                                 "renamed?); re-run the solving run")  # fmt: skip
            differs = saved.mismatch(sub.passive, sub.q, sub.boundary, problem.lam, None if is_basis else h_components[j], sub.members)
            if differs:
                raise ComponentsMismatch(path, differs)
            out[j, is_basis] = saved
    return out
