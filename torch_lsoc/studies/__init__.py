"""Studies: the paper's experiments (discrete and continuous) as Hydra-free functions, build → run every mode → a typed result.

``discrete_study``, ``continuous_study`` and ``learned_training_study`` (the learned values of
the continuous examples, trained with checkpoints that resume).

A study takes a validated problem (built from :mod:`torch_lsoc.models`) and its random streams
(the continuous study one :class:`NoiseStreams` for every draw, the discrete one the generator of
its team episodes), and returns frozen dataclasses whose ``as_dict`` is what ``results.json`` holds. Shapes: ``E`` episodes, ``N`` agents, ``F`` tasks, ``n`` steps.
"""

from ._components import KINDS, ComponentsMismatch, component_path, load_components, save_components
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
from ._learned_training import (
    LearnedTraining,
    LearnedTrainingResult,
    StageSummary,
    SubsystemTraining,
    TrainingHooks,
    TrainingStarts,
    checkpoint_path,
    learned_training_study,
    reference_runs,
    target_family,
)
from ._results import ContinuousResult, ModeResult, OpenLoopReference, along_track_bound, mode_result
from ._streams import COMPOSITE, NoiseStreams
from ._study import continuous_study
from ._team_closed_loop import TeamClosedLoop, closed_loop_checkpoint
from ._team_rounds import TeamRounds, team_success

__all__ = [
    "COMPOSITE", "GRID", "KINDS", "OFFLINE_DISTURBANCES", "OFFLINE_WEIGHTS", "OPEN_LOOP_EPISODES",
    "ComponentsMismatch", "ContinuousProblem", "ContinuousResult", "DiscreteProblem", "DiscreteResult", "EpisodeSummary", "LearnedTraining",
    "LearnedTrainingResult", "ModeResult", "ModeRuns", "NoiseStreams", "OpenLoopReference", "StageSummary", "StudyHooks",
    "SubsystemResult", "SubsystemTraining", "TeamClosedLoop", "TeamPolicy", "TeamRounds", "TrainingHooks", "TrainingStarts",
    "along_track_bound", "checkpoint_path", "closed_loop_checkpoint", "component_path", "continuous_study", "discrete_study", "episode_summary", "learned_modes",
    "learned_training_study", "load_components", "max_abs_finite", "mode_result", "open_loop_reference", "recorded_mixing", "reference_runs",
    "sampled_modes", "save_components", "shared_plant_noise", "simulate_policies", "subsystem_models", "target_family", "team_success",
]
