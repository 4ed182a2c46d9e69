"""Learned desirability: a neural value ``V_θ^f(x, t)`` of ``F`` tasks, trained on rollouts, used with no rollouts.

Shapes: ``F`` tasks, ``B`` any batch, ``N`` steps, ``nx``/``nu`` state and control dims, ``p`` task parameters.
"""

from ._checkpoint import load_value_network, problem_fingerprint, read_checkpoint, save_checkpoint
from ._losses import LOSSES, QUADRATURES, path_loss, step_terms
from ._mlp import ACTIVATIONS, GradientMLP
from ._model import LearnedDesirability, composite_log_z
from ._paths import TrainingPaths, sample_training_paths
from ._relative_entropy import closed_loop_costs, relative_entropy_loss
from ._sampling import BoxStarts, BoxTasks, GaussianStarts, MixedStarts, TrajectoryStarts
from ._team import component_team_runs, subsystem_models, team_starts
from ._team_closed_loop import TeamClosedLoopHistory, TeamClosedLoopTrainer, team_closed_loop_costs
from ._training import TrainingConfig, TrainingDiverged, TrainingHistory, ValueTrainer
from ._value import ConditionedValueNetwork, TaskValues, ValueNetwork, actuated_coordinates

__all__ = [
    "ACTIVATIONS", "LOSSES", "QUADRATURES", "BoxStarts", "BoxTasks", "ConditionedValueNetwork", "GaussianStarts", "GradientMLP",
    "LearnedDesirability", "MixedStarts", "TaskValues", "TrainingConfig", "TrainingDiverged", "TrainingHistory",
    "TrainingPaths", "TrajectoryStarts", "ValueNetwork", "ValueTrainer", "actuated_coordinates", "closed_loop_costs", "component_team_runs", "composite_log_z", "load_value_network", "path_loss",
    "problem_fingerprint", "read_checkpoint", "relative_entropy_loss", "sample_training_paths", "save_checkpoint", "step_terms", "subsystem_models", "team_starts",
    "TeamClosedLoopHistory", "TeamClosedLoopTrainer", "team_closed_loop_costs",
]
