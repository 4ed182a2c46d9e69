"""Save solved components with their problem, atomically, and load them back to compose later."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from .._atomic import write_atomic
from .._safe_load import check_archive, check_loadable, one_line
from .._validate import tolerance
from ._passive import KroneckerPassive, PassiveFactor, as_passive
from ._problem import FirstExitProblem, check_lam, format_state, make_problem

FORMAT = "torch_lsoc.components/1"
_KEYS = ("factors", "q", "boundary", "log_z_boundary", "lam", "log_z", "metadata")


@dataclass
class SolvedComponents:
    """``log_z (F, S_1..S_k)`` of ``F`` component tasks, their problem, free-form metadata
    (JSON-like: targets, names, config) and whether the solve converged.

    Attributes:
        converged: ``Solution.converged`` of the solve that gave ``log_z``; :meth:`load` refuses a
            file that says False unless asked (:meth:`from_solution` fills it in).
    """

    problem: FirstExitProblem
    log_z: Tensor
    metadata: dict = field(default_factory=dict)
    converged: bool = True

    @classmethod
    def from_solution(cls, solution, metadata: dict | None = None) -> SolvedComponents:
        """A :class:`~torch_lsoc.discrete._solve.Solution`'s ``log_z`` and problem, with its
        convergence (``converged``, and ``solve``: iterations and error estimate, in ``metadata``)."""
        meta = {**(metadata or {}), "solve": solution.describe()}
        return cls(solution.problem, solution.log_z, meta, bool(solution.converged))

    def save(self, path: str | os.PathLike) -> Path:
        """Write to ``path`` atomically (a temporary file in the same folder, then a rename).

        Raises ``TypeError`` before writing if ``metadata`` holds anything the safe loader of
        :meth:`load` cannot read back (a ``pathlib.Path``, a numpy scalar, ...).
        """
        check_loadable(self.metadata, "metadata")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        p = self.problem
        payload = {
            "format": FORMAT,
            "factors": [{"successors": f.successors.cpu(), "log_p": f.log_p.cpu()} for f in p.passive.factors],
            "q": p.q.cpu(),
            "boundary": p.boundary.cpu(),
            "log_z_boundary": p.log_z_boundary.cpu(),
            "lam": float(p.lam),
            "log_z": self.log_z.cpu(),
            "metadata": self.metadata,
            "converged": bool(self.converged),
        }
        write_atomic(path, lambda f: torch.save(payload, f))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None, *, allow_unconverged: bool = False) -> SolvedComponents:
        """Load what :meth:`save` wrote (tensors only: safe ``weights_only`` unpickling), checked.

        Raises ``ValueError`` naming the file when it cannot be read (empty, truncated, not a
        torch file), is not a components file, its ``log_z`` does not fit its problem (shape,
        dtype, NaN or ``+inf``), or its solve did not converge (unless ``allow_unconverged``).
        """
        check_archive(path)
        try:
            payload = torch.load(path, map_location=map_location, weights_only=True)
        except (FileNotFoundError, PermissionError, IsADirectoryError):
            raise
        except Exception as err:  # zip/pickle errors of a truncated, empty or foreign file
            raise _unreadable(path, err) from None
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise ValueError(f"{path} is not a torch_lsoc components file (format {found!r})")
        missing = [k for k in _KEYS if k not in payload]
        if missing:
            raise ValueError(f"{path} is an incomplete components file: it has no {', '.join(missing)}")
        problem = _checked_problem(path, payload)
        _check_log_z(path, problem, payload["log_z"])
        # Files written before convergence was recorded carry no flag: their solves were judged then.
        converged = bool(payload.get("converged", True))
        if not converged and not allow_unconverged:
            solve = payload["metadata"].get("solve", "no details saved") if isinstance(payload["metadata"], dict) else ""
            raise ValueError(
                f"{path} holds components whose solve did not converge ({solve}); re-solve them with a larger "
                "max_iter, or pass allow_unconverged=True to use them anyway"
            )
        return cls(problem, payload["log_z"], payload["metadata"], converged)

    def mismatch(self, passive, q: Tensor, boundary: Tensor, lam: float, h: Tensor | None = None,
                 members: Sequence[int] | None = None) -> str | None:  # fmt: skip
        """The first part of the saved problem that is not the given one, or ``None`` if it is.

        Parts, in an order where each check can run (another graph gives other shapes):
        ``members`` (``metadata["members"]`` against ``members``), ``state_shape``, ``passive``,
        ``boundary``, ``q``, ``lam`` and, with final costs ``h (F, *S)``, ``final_costs``. Values
        agree to the coarser dtype's ``saved_problem`` tolerance, so a float64 save can be used in float32.
        """
        p = self.problem
        saved_members = self.metadata.get("members") if isinstance(self.metadata, dict) else None
        factors = as_passive(passive).factors  # any P that solve takes: a tensor, a factor, factors
        checks = [
            ("members", lambda: saved_members is None or members is None or list(saved_members) == list(members)),
            ("state_shape", lambda: p.state_shape == tuple(q.shape)),
            ("passive", lambda: len(p.passive.factors) == len(factors)
             and all(_close(a.dense(), b.dense()) for a, b in zip(p.passive.factors, factors, strict=True))),
            ("boundary", lambda: torch.equal(p.boundary, boundary)),
            ("q", lambda: _close(p.q, q)),
            ("lam", lambda: p.lam == lam),
        ]
        if h is not None:
            checks.append(("final_costs", lambda: _close(p.log_z_boundary, torch.where(boundary, -h / lam, -torch.inf))))
        return next((part for part, same in checks if not same()), None)


def _unreadable(path, err: Exception) -> ValueError:
    return ValueError(
        f"{path} cannot be read as a torch_lsoc components file ({one_line(err)}): it is empty, truncated or "
        "not such a file; save it again (re-run the run that solved it)"
    )


def _close(saved: Tensor, given: Tensor) -> bool:
    # The coarser dtype's tolerance: a float64 save may be used in float32.
    rtol = max(tolerance("saved_problem", saved.dtype), tolerance("saved_problem", given.dtype))
    return saved.shape == given.shape and torch.allclose(saved.double(), given.double(), rtol=rtol)


def _checked_problem(path, payload: dict) -> FirstExitProblem:
    """The saved problem, checked as :func:`solve` checks its inputs (row-stochastic factors, ``q``
    finite and ``>= 0``, a bool boundary, ``λ > 0``, one dtype and device, final costs ``-inf`` off the
    boundary): a damaged or hand-edited file would otherwise compose on another problem than it says."""
    try:
        passive = KroneckerPassive([_checked_factor(f) for f in payload["factors"]])
        log_z_b, boundary, lam = payload["log_z_boundary"], payload["boundary"], float(payload["lam"])
        if not isinstance(log_z_b, Tensor) or not isinstance(boundary, Tensor) or boundary.dtype != torch.bool:
            raise TypeError("its boundary must be a bool mask and its final costs a tensor")
        if log_z_b.shape[1:] != boundary.shape or bool((~boundary & (log_z_b > -math.inf)).any()):
            raise ValueError("its final costs (log_z_boundary) must be -inf off the boundary")
        # Validated as the solver's inputs, h = -λ log_z_b on the boundary; the saved values are kept as they are.
        make_problem(passive, payload["q"], boundary, torch.where(boundary, log_z_b * -check_lam(lam), 0), lam)
    except (TypeError, ValueError, KeyError, IndexError, RuntimeError) as err:
        raise ValueError(f"{path} holds an invalid problem ({one_line(err)}): the file is damaged, re-run the run that solved it") from None
    return FirstExitProblem(passive, payload["q"], boundary, log_z_b, lam)


def _checked_factor(saved: dict) -> PassiveFactor:
    """A factor from its saved padded lists, its matrix checked as :class:`PassiveFactor` checks one."""
    successors, log_p = saved["successors"], saved["log_p"]
    if not (isinstance(successors, Tensor) and isinstance(log_p, Tensor)) or successors.shape != log_p.shape or log_p.ndim != 2:
        raise ValueError("a factor's successors and log_p must be tensors of one (S, D) shape")
    if successors.dtype != torch.int64 or bool(((successors < 0) | (successors >= log_p.shape[0])).any()):
        raise ValueError(f"a factor's successors must be int64 state indices in [0, {log_p.shape[0]})")
    factor = PassiveFactor.from_lists(successors, log_p)
    PassiveFactor(factor.dense())  # raises on NaN, negative or non-stochastic rows
    return factor


def _check_log_z(path, problem: FirstExitProblem, log_z) -> None:
    """``log_z`` must be ``(F, *S)`` like the problem's final costs, of ``q``'s dtype, without NaN or ``+inf``."""
    shape = problem.state_shape
    q, bound = problem.q, problem.log_z_boundary
    if not isinstance(q, Tensor) or tuple(q.shape) != shape or not isinstance(bound, Tensor) or tuple(bound.shape[1:]) != shape:
        raise ValueError(f"{path} is inconsistent: its q and final costs do not have its passive dynamics' state shape {shape}")
    expected = (bound.shape[0], *shape)
    if not isinstance(log_z, Tensor) or tuple(log_z.shape) != expected:
        found = tuple(log_z.shape) if isinstance(log_z, Tensor) else type(log_z).__name__
        raise ValueError(f"{path}: log_z must be (F, *S) = {expected} for its {bound.shape[0]} tasks, got {found}")
    if log_z.dtype != q.dtype:
        raise ValueError(f"{path}: log_z is {log_z.dtype} but its problem is {q.dtype}")
    bad = torch.isnan(log_z) | (log_z == math.inf)
    if bool(bad.any()):
        task, flat = bad.flatten(1).nonzero()[0].tolist()
        value = log_z.flatten(1)[task, flat].item()
        raise ValueError(
            f"{path}: log_z is {value} at state {format_state(flat, shape)} of task {task} (and {int(bad.sum()) - 1} more): "
            "a solved log_z is finite or -inf; the file is damaged, re-run the run that solved it"
        )
