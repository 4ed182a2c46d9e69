"""Recordings of a team run's time-indexed joint controls and ``log Ẑ``, and their replay as a model.

The paper's offline composition drives a new task from the components' recordings, with no new
rollouts; :class:`RecordedDesirability` interpolates them in time (the paper's suggested remedy
for control updates that do not fall on recorded steps). Shapes: ``n`` recorded steps, ``F``
component recordings, ``nu`` a subsystem's joint control dimension, ``E`` optional parallel
episodes (:meth:`TeamRecording.stack`), ``B`` any batch of states.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .._atomic import write_atomic
from .._safe_load import check_archive, check_loadable, one_line
from .._validate import check_like
from ._estimate import DesirabilityEstimate


@dataclass(frozen=True)
class TeamRecording:
    """One team run, per central agent ``j``: its subsystem's joint control and ``log Ẑ`` at each step.

    Attributes:
        times: ``(n,)`` increasing control times.
        controls: ``{agent j: (n, *E, nu_j)}``.
        log_z: ``{agent j: (n, *E)}``.
        meta: free-form JSON-like description (task, seed, ...).
        plant_noise: ``(n, *E, N, nu_a)`` the standard-normal increments of the plant's disturbance
            during the run (a simulation knows them), or ``None``; ``run_team(plant_noise=...)``
            replays another run under the same disturbance realisation.

    ``E`` is empty for one episode; :meth:`stack` makes ``E`` parallel episodes of one-episode recordings.
    """

    times: Tensor
    controls: dict[int, Tensor]
    log_z: dict[int, Tensor]
    meta: dict = field(default_factory=dict)
    plant_noise: Tensor | None = None

    def __post_init__(self):
        n = self.times.shape[0]
        if self.times.ndim != 1 or n == 0:
            raise ValueError(f"times must be (n,) with n >= 1, got shape {tuple(self.times.shape)}")
        if n > 1 and not bool((self.times[1:] > self.times[:-1]).all()):
            raise ValueError("times must be strictly increasing")
        if set(self.controls) != set(self.log_z):
            raise ValueError(f"controls and log_z must name the same agents, got {sorted(self.controls)} and {sorted(self.log_z)}")
        episodes = {tuple(c.shape[1:-1]) for c in self.controls.values()}
        if len(episodes) > 1:
            raise ValueError(f"controls disagree on the episode dimensions: {sorted(episodes)}")
        E = episodes.pop() if episodes else ()
        for agent in self.controls:
            if self.controls[agent].ndim < 2 or self.controls[agent].shape[0] != n:
                raise ValueError(f"controls[{agent}] must be (n, *E, nu) with n = {n}, got {tuple(self.controls[agent].shape)}")
            if self.log_z[agent].shape != (n, *E):
                raise ValueError(f"log_z[{agent}] must be (n, *E) = {(n, *E)}, got {tuple(self.log_z[agent].shape)}")
        if self.plant_noise is not None and (self.plant_noise.ndim != 3 + len(E) or self.plant_noise.shape[: 1 + len(E)] != (n, *E)):
            raise ValueError(
                f"plant_noise must be (n, N, nu_a) with n = {n} (with E = {E} episodes: (n, *E, N, nu_a)), "
                f"got {tuple(self.plant_noise.shape)}"
            )
        self._check_one_dtype()

    def _tensors(self) -> dict[str, Tensor]:
        named = {"times": self.times}
        named.update({f"controls[{a}]": c for a, c in self.controls.items()})
        named.update({f"log_z[{a}]": v for a, v in self.log_z.items()})
        if self.plant_noise is not None:
            named["plant_noise"] = self.plant_noise
        return named

    def _check_one_dtype(self) -> None:
        """Every tensor floating, of ``times``' dtype and device (a replay would mix them silently or fail deep inside)."""
        for name, t in self._tensors().items():
            if not isinstance(t, Tensor) or not t.is_floating_point():
                raise TypeError(f"{name} must be a floating tensor, got {getattr(t, 'dtype', type(t).__name__)}")
            if t.dtype != self.times.dtype or t.device != self.times.device:
                raise TypeError(
                    f"{name} is {t.dtype} on {t.device} but times is {self.times.dtype} on {self.times.device}: "
                    "a recording holds one dtype and device (convert them with .to())"
                )

    @property
    def dtype(self) -> torch.dtype:
        return self.times.dtype

    @property
    def episodes(self) -> tuple[int, ...]:
        """The episode dimensions ``E`` (empty for one episode)."""
        return tuple(next(iter(self.controls.values())).shape[1:-1])

    @classmethod
    def stack(cls, recordings: Sequence[TeamRecording]) -> TeamRecording:
        """One-episode recordings on one time grid as one recording of ``E = len(recordings)`` episodes.

        ``plant_noise`` is kept when every recording has it; ``meta`` becomes ``{"episodes": [meta, ...]}``.
        """
        if not recordings:
            raise ValueError("TeamRecording.stack needs at least one recording")
        first = recordings[0]
        _check_same_dtype(recordings)
        for e, rec in enumerate(recordings):
            if rec.episodes:
                raise ValueError(f"recording {e} already has episode dimensions {rec.episodes}")
            if rec.times.shape != first.times.shape or not torch.allclose(rec.times, first.times):
                raise ValueError(f"recording {e} is at other times than recording 0")
            if set(rec.controls) != set(first.controls):
                raise ValueError(f"recording {e} has agents {sorted(rec.controls)}, recording 0 {sorted(first.controls)}")
        noises = [rec.plant_noise for rec in recordings]
        return cls(
            times=first.times,
            controls={a: torch.stack([rec.controls[a] for rec in recordings], dim=1) for a in first.controls},
            log_z={a: torch.stack([rec.log_z[a] for rec in recordings], dim=1) for a in first.controls},
            meta={"episodes": [dict(rec.meta) for rec in recordings]},
            plant_noise=None if any(v is None for v in noises) else torch.stack(noises, dim=1),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically: a temporary file in the same folder, flushed to disk, then ``os.replace``.

        Raises ``TypeError`` before writing if ``meta`` (or an agent id) holds anything the safe
        loader of :meth:`load` cannot read back (a ``pathlib.Path``, a numpy scalar, ...).
        """
        check_loadable(self.meta, "meta")
        check_loadable(list(self.controls), "the agent ids")
        payload = {"times": self.times, "controls": dict(self.controls), "log_z": dict(self.log_z), "meta": dict(self.meta),
                   "plant_noise": self.plant_noise}
        write_atomic(path, lambda fh: torch.save(payload, fh))

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None) -> TeamRecording:
        """Load what :meth:`save` wrote (safe ``weights_only`` unpickling); ``ValueError`` naming the
        file when it is empty, truncated or not a recording."""
        check_archive(path)
        try:
            payload = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
        except (FileNotFoundError, PermissionError, IsADirectoryError):
            raise
        except Exception as err:  # zip/pickle errors of a truncated, empty or foreign file
            raise ValueError(f"{path} cannot be read as a team recording ({one_line(err)}): it is empty, truncated or not such a file") from None
        if not isinstance(payload, dict) or not {"times", "controls", "log_z"} <= set(payload):
            raise ValueError(f"{path} is not a team recording (it has no times, controls and log_z)")
        return cls(payload["times"], payload["controls"], payload["log_z"], payload.get("meta", {}), payload.get("plant_noise"))


def _check_same_dtype(recordings: Sequence[TeamRecording]) -> None:
    first = recordings[0]
    for i, rec in enumerate(recordings):
        if rec.times.dtype != first.times.dtype or rec.times.device != first.times.device:
            raise TypeError(
                f"recording {i} is {rec.times.dtype} on {rec.times.device} but recording 0 is {first.times.dtype} on "
                f"{first.times.device}: record the components with one dtype and device (or convert them)"
            )


class RecordedDesirability:
    """``F`` component recordings of one subsystem as a desirability model of time only.

    ``estimate(x, t)`` returns the components' recorded ``log Ẑ^f`` and joint control at time
    ``t`` (linear interpolation between recorded steps, held constant outside them) for every
    state in ``x``: the recorded values are along the component runs' own trajectories, which is
    the approximation of the paper's offline mode. Recordings of ``E`` episodes
    (:meth:`TeamRecording.stack`) give episode ``e``'s values to the states of episode ``e``:
    ``x``'s batch must then end in ``E``.

    Args:
        recordings: the ``F`` component runs, recorded at the same times.
        agent: central agent ``j`` of the subsystem.
        interpolation: ``"linear"`` or ``"previous"`` (the last recorded step at or before ``t``).
        desirability: ``"recorded"``: the components' recorded ``log Ẑ^f(t)``, so a composite mixes with
            Theorem 2's ``W_f = softmax_f(log w̃_f + log Ẑ^f)``. ``"equal"``: ``log Ẑ^f = 0`` for
            every task, so the composite mixes with the kernel weights ``w̃`` alone, constant in
            time (the paper's eq. for the weights read literally: offline, the components'
            desirabilities at the new run's state are not known, and the recorded ones belong to
            other states).
    """

    def __init__(self, recordings: Sequence[TeamRecording], agent: int, interpolation: str = "linear",
                 desirability: str = "recorded"):
        if not recordings:
            raise ValueError("RecordedDesirability needs at least one recording")
        if interpolation not in ("linear", "previous"):
            raise ValueError(f"interpolation must be 'linear' or 'previous', got {interpolation!r}")
        if desirability not in ("recorded", "equal"):
            raise ValueError(f"desirability must be 'recorded' or 'equal', got {desirability!r}")
        times = recordings[0].times
        _check_same_dtype(recordings)
        for f, rec in enumerate(recordings):
            if agent not in rec.controls:
                raise ValueError(f"recording {f} has no subsystem of agent {agent} (it has {sorted(rec.controls)})")
            if rec.times.shape != times.shape or not torch.allclose(rec.times, times):
                raise ValueError(f"recording {f} is at other times than recording 0; record components on one time grid")
        shapes = sorted({tuple(rec.controls[agent].shape) for rec in recordings})
        if len(shapes) != 1:
            raise ValueError(f"recordings disagree on the shape (n, *E, nu) of agent {agent}'s joint controls: {shapes}")
        self.times = times
        self.controls = torch.stack([rec.controls[agent] for rec in recordings]).to(times)  # (F, n, *E, nu)
        self.log_z = torch.stack([rec.log_z[agent] for rec in recordings]).to(times)  # (F, n, *E)
        if desirability == "equal":
            self.log_z = torch.zeros_like(self.log_z)
        self.n_tasks, self.nu = self.controls.shape[0], self.controls.shape[-1]
        self.episodes = tuple(self.log_z.shape[2:])
        self.linear = interpolation == "linear"

    def _at(self, t: float) -> tuple[Tensor, Tensor]:
        n = self.times.shape[0]
        if n == 1:
            return self.log_z[:, 0], self.controls[:, 0]
        if not math.isfinite(float(t)):
            raise ValueError(f"t must be a finite time, got {t}")
        t = torch.as_tensor(float(t), dtype=self.times.dtype, device=self.times.device)
        i = (torch.searchsorted(self.times, t.reshape(1), right=True) - 1).clamp(0, n - 2)[0]
        if not self.linear:
            i = torch.where(t >= self.times[i + 1], i + 1, i)
            return self.log_z[:, i], self.controls[:, i]
        a = ((t - self.times[i]) / (self.times[i + 1] - self.times[i])).clamp(0.0, 1.0)
        return torch.lerp(self.log_z[:, i], self.log_z[:, i + 1], a), torch.lerp(self.controls[:, i], self.controls[:, i + 1], a)

    def estimate(self, x: Tensor, t: float) -> DesirabilityEstimate:
        """``x (*B, nx)`` -> ``log_z (F, *B)``, ``control (F, *B, nu)`` (recorded: the same for every
        state of an episode)."""
        log_z, control = self._at(t)  # (F, *E), (F, *E, nu)
        batch, E = x.shape[:-1], self.episodes
        if tuple(batch[len(batch) - len(E):]) != E or len(batch) < len(E):
            raise ValueError(f"the recordings have episode dimensions E = {E}: x must be (*B, E, nx), got {tuple(x.shape)}")
        check_like(x, "x", log_z.dtype, log_z.device, "the recording")
        pad = (1,) * (len(batch) - len(E))
        log_z = log_z.reshape(self.n_tasks, *pad, *E).expand(self.n_tasks, *batch)
        control = control.reshape(self.n_tasks, *pad, *E, self.nu).expand(self.n_tasks, *batch, self.nu)
        return DesirabilityEstimate(log_z=log_z, control=control)
