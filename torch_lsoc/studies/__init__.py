"""Studies: the paper's experiments (discrete and continuous) as Hydra-free functions, build → run every mode → a typed result.

A study takes a validated problem (built from :mod:`torch_lsoc.models`) and its random streams
(the continuous study one :class:`NoiseStreams` for every draw, the discrete one the generator of
its team episodes), and returns frozen dataclasses whose ``as_dict`` is what ``results.json`` holds. Shapes: ``E`` episodes, ``N`` agents, ``F`` tasks, ``n`` steps.
"""

from ._continuous import (
    OFFLINE_DISTURBANCES,
    OFFLINE_WEIGHTS,
    OPEN_LOOP_EPISODES,
    ContinuousProblem,
    ModeRuns,
    open_loop_reference,
    recorded_mixing,
    sampled_modes,
    shared_plant_noise,
)
from ._discrete import (
    DiscreteProblem,
    DiscreteResult,
    EpisodeSummary,
    StudyHooks,
    SubsystemResult,
    TeamPolicy,
    discrete_study,
    episode_summary,
    max_abs_finite,
    simulate_policies,
)
from ._learned import GRID, learned_modes, subsystem_models
from ._results import ContinuousResult, ModeResult, OpenLoopReference, along_track_bound, mode_result
from ._streams import COMPOSITE, NoiseStreams
from ._study import continuous_study

__all__ = [
    "COMPOSITE", "GRID", "DiscreteProblem", "DiscreteResult", "EpisodeSummary", "StudyHooks", "SubsystemResult",
    "TeamPolicy", "discrete_study", "episode_summary", "max_abs_finite", "simulate_policies", "OFFLINE_DISTURBANCES", "OFFLINE_WEIGHTS", "OPEN_LOOP_EPISODES", "ContinuousProblem",
    "ContinuousResult", "ModeResult", "ModeRuns", "NoiseStreams", "OpenLoopReference", "along_track_bound",
    "continuous_study", "learned_modes", "mode_result", "open_loop_reference", "recorded_mixing", "sampled_modes",
    "shared_plant_noise", "subsystem_models",
]
