"""Continuous-time LSOC: control-affine SDEs, path-integral estimation, composition, team MPC.

Shapes (see docs/math.md): ``F`` tasks, ``K`` rollouts, ``T`` steps, ``N`` agents, ``B`` any batch,
``nx``/``nu`` state and control dimensions.
"""

from .closed_loop import TeamTrajectory, path_cost, run_team
from .composition import compose_estimate
from .costs import GoalDistanceCost, PairDistanceCost, QuadraticCost, SumCost, member_positions
from .dynamics import ControlAffineSDE, LinearSDE
from .estimate import DesirabilityEstimate, DesirabilityModel, effective_sample_size
from .final_costs import ComposedFinalCost, DistanceFinalCost, QuadraticFinalCost, TargetDistanceFinalCost
from .gradient import GradientDesirability
from .mpc import BlendedPolicy, ComposedPolicy, Policy, PolicyStep, RecedingHorizonController, subsystem_controllers
from .noise import ControlNoise
from .path_integral import PathIntegralEstimator, path_integral_estimate
from .recording import RecordedDesirability, TeamRecording
from .rollout import Rollouts, euler_maruyama_step, sample_rollouts
from .team import TeamDynamics

__all__ = [
    "BlendedPolicy", "ComposedFinalCost", "ComposedPolicy", "ControlAffineSDE", "ControlNoise", "DesirabilityEstimate",
    "DesirabilityModel", "DistanceFinalCost", "GoalDistanceCost", "GradientDesirability", "LinearSDE", "PairDistanceCost",
    "PathIntegralEstimator", "Policy", "PolicyStep", "QuadraticCost", "QuadraticFinalCost",
    "RecedingHorizonController", "RecordedDesirability", "Rollouts", "SumCost", "TargetDistanceFinalCost", "TeamDynamics",
    "TeamRecording", "TeamTrajectory", "compose_estimate", "effective_sample_size",
    "euler_maruyama_step", "member_positions", "path_cost", "path_integral_estimate", "run_team",
    "sample_rollouts", "subsystem_controllers",
]
