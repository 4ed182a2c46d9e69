"""Learned desirability: a neural value ``V_θ^f(x, t)`` of ``F`` tasks, trained on rollouts, used with no rollouts.

Shapes: ``F`` tasks, ``B`` any batch, ``N`` steps, ``nx``/``nu`` state and control dims, ``p`` task parameters.
"""

from .checkpoint import load_value_network, problem_fingerprint, read_checkpoint, save_checkpoint
from .losses import LOSSES, path_loss, step_terms
from .mlp import ACTIVATIONS, GradientMLP
from .model import LearnedDesirability, composite_log_z
from .paths import TrainingPaths, sample_training_paths
from .relative_entropy import closed_loop_costs, relative_entropy_loss
from .sampling import BoxStarts, BoxTasks, GaussianStarts, MixedStarts, TrajectoryStarts
from .team import component_team_runs, team_starts
from .training import TrainingConfig, TrainingDiverged, TrainingHistory, ValueTrainer
from .value import ConditionedValueNetwork, TaskValues, ValueNetwork, actuated_coordinates

__all__ = [
    "ACTIVATIONS", "LOSSES", "BoxStarts", "BoxTasks", "ConditionedValueNetwork", "GaussianStarts", "GradientMLP",
    "LearnedDesirability", "MixedStarts", "TaskValues", "TrainingConfig", "TrainingDiverged", "TrainingHistory",
    "TrainingPaths", "TrajectoryStarts", "ValueNetwork", "ValueTrainer", "actuated_coordinates", "closed_loop_costs", "component_team_runs", "composite_log_z", "load_value_network", "path_loss",
    "problem_fingerprint", "read_checkpoint", "relative_entropy_loss", "sample_training_paths", "save_checkpoint", "step_terms", "team_starts",
]
