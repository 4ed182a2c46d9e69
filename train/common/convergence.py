"""Every iterative result of a run, converged or not: recorded with how far it got, and by default
an unconverged one stops the run with one line naming it and the fix.

``allow_unconverged=true`` keeps the run going; the record then says ``converged: false`` in
``results.json``, the saved files' metadata, the printed report and tensorboard.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

from .config import ConfigError, ConfigWarning

ALLOW_KEY = "allow_unconverged"


class UnconvergedError(ConfigError):
    """A solve or evaluation that did not converge; the message names it, how far it got, and the fix."""


class Convergence:
    """``{subsystem: {phase: {"converged": bool, ...details}}}`` of one run.

    Args:
        allow: keep going past an unconverged result (``allow_unconverged``).
        fix: what to change for a converged result, e.g. "raise solver.max_iter (now 4) or loosen solver.tol".
    """

    def __init__(self, allow: bool, fix: str):
        self.allow, self.fix = bool(allow), fix
        self.records: dict[int, dict[str, dict]] = {}

    def record(self, phase: str, subsystem: int, converged: bool, detail: str, numbers: Mapping | None = None,
               fix: str | None = None) -> None:
        """Record one result; raise :class:`UnconvergedError` if it did not converge and that is not
        allowed (else warn). ``fix``: this result's remedy instead of the run's ("" for none)."""
        entry = {"converged": bool(converged), "detail": detail, **dict(numbers or {})}
        self.records.setdefault(subsystem, {})[phase] = entry
        if converged:
            return
        if not self.allow:
            remedy = self.fix if fix is None else fix
            raise UnconvergedError(
                f"{phase}: subsystem {subsystem} did not converge ({detail}); {remedy + ', or ' if remedy else ''}pass "
                f"{ALLOW_KEY}=true to keep going with its results marked converged: false"
            )
        warnings.warn(ConfigWarning(f"{phase}: subsystem {subsystem} did not converge ({detail}); going on ({ALLOW_KEY}=true)"), stacklevel=2)

    def solution(self, phase: str, subsystem: int, solution) -> None:
        """A :class:`torch_lsoc.discrete.Solution`."""
        numbers = {k: getattr(solution, k) for k in ("iterations", "error_estimate", "tol", "residual", "method")}
        self.record(phase, subsystem, solution.converged, solution.describe(), numbers)

    def of(self, subsystem: int) -> dict:
        """``{"converged": all phases, "phases": {phase: {...}}}`` of one subsystem, for results.json."""
        phases = self.records.get(subsystem, {})
        return {"converged": all(p["converged"] for p in phases.values()), "phases": phases}

    @property
    def converged(self) -> bool:
        return all(p["converged"] for phases in self.records.values() for p in phases.values())

    def unconverged(self) -> list[str]:
        """``"phase, subsystem j: detail"`` of every unconverged result."""
        return [
            f"{phase}, subsystem {j}: {p['detail']}"
            for j, phases in self.records.items()
            for phase, p in phases.items()
            if not p["converged"]
        ]
