"""One reproducible noise object per study run: every random stream it draws, derived from one seed.

A study never does seed arithmetic of its own: it asks this object for the stream of a named
purpose and index, so the same seed gives the same draws on the same device (another device's
generator draws other numbers than the CPU's). The seeds are the ones the paper's runs were made
with, so their numbers reproduce; two purposes can meet on one seed, which
:meth:`NoiseStreams.seed_of` shows:

- the open-loop reference always shares the plant's seed;
- at run seed 0 (the default), the plant, component 1's controller and the region all start
  from seed 0;
- at run seed 0, fresh episode ``e``'s plant disturbance has the seed of component ``e + 2``'s
  controller, and episode 998's that of the online composite. These meet in the offline
  composites and the replays under the fresh disturbance: episode 0's disturbance (and, with
  three tasks, episode 1's) comes from the uniforms that component 2's (3's) controller drew its
  first step's rollout noise from: in float32 on CPU the first numbers are equal; in float64 on
  CPU the rollouts' normals (:func:`~torch_lsoc.continuous._rollout.standard_normal`, the
  inverse CDF of each uniform) come from the uniforms that ``torch.randn`` turns into the
  disturbance (by the Box–Muller transform, in blocks of 16).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# purpose -> (offset, stride of the run seed, stride of the index): the stream's seed is
# offset + stride * seed + index_stride * index.
_PURPOSES = {
    "plant": (0, 1, 0),  # the closed-loop plant disturbance of the sampled modes
    "controller": (0, 1000, 1),  # component f's path-integral controller (index f; 999: the online composite)
    "fresh_episode": (1, 100_003, 1),  # episode e's fresh plant disturbance (index e)
    "open_loop": (0, 1, 0),  # the open-loop reference's Monte Carlo draws
    "reference_controller": (7000, 1000, 1),  # the path-integral runs of component f that seed training starts
    "reference_plant": (8000, 1000, 1),  # their plant disturbance
    "team_round": (60_000, 1000, 1),  # team round r's runs (index 10 r + conditioned)
    "region": (0, 0, 0),  # the states a learned value is checked over: one sample for every run seed
}
COMPOSITE = 999  # the controller index of the online composite


@dataclass(frozen=True)
class NoiseStreams:
    """The random streams of one run of a study: ``seed`` and the ``device`` its tensors live on."""

    seed: int
    device: torch.device | str = "cpu"

    def seed_of(self, purpose: str, index: int = 0) -> int:
        """The seed of ``purpose`` (one of :data:`_PURPOSES`) and ``index``."""
        if purpose not in _PURPOSES:
            raise ValueError(f"unknown noise purpose {purpose!r}: one of {sorted(_PURPOSES)}")
        offset, seed_stride, index_stride = _PURPOSES[purpose]
        return offset + seed_stride * self.seed + index_stride * index

    def generator(self, purpose: str, index: int = 0) -> torch.Generator:
        """A fresh generator for ``purpose`` and ``index``, on the run's device."""
        return torch.Generator(device=self.device).manual_seed(self.seed_of(purpose, index))

    def fresh_plant_noise(self, n_steps: int, episodes: int, n_agents: int, nu: int, dtype: torch.dtype) -> Tensor:
        """``(n_steps, E, N, nu)`` standard normal plant noise of episodes no recording or training
        saw (but for the seed-0 meetings the module lists): episode ``e`` from its own stream, as a
        one-episode team run would draw it."""
        return torch.stack([
            torch.randn((n_steps, n_agents, nu), generator=self.generator("fresh_episode", e), dtype=dtype, device=self.device)
            for e in range(episodes)
        ], dim=1)  # fmt: skip
