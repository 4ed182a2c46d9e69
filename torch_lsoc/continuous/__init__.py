"""Continuous-time LSOC: control-affine SDEs, path-integral estimation, composition, team MPC.

Shapes (see docs/math.md): ``F`` tasks, ``K`` rollouts, ``T`` steps, ``N`` agents, ``B`` any batch,
``nx``/``nu`` state and control dimensions.
"""

from ._closed_loop import TeamTrajectory, path_cost, run_team
from ._composition import compose_estimate
from ._costs import GoalDistanceCost, PairDistanceCost, QuadraticCost, SumCost, member_positions
from ._dynamics import ControlAffineSDE, LinearSDE
from ._estimate import DesirabilityEstimate, DesirabilityModel, effective_sample_size
from ._final_costs import ComposedFinalCost, DistanceFinalCost, QuadraticFinalCost, TargetDistanceFinalCost
from ._gradient import GradientDesirability
from ._mpc import BlendedPolicy, ComposedPolicy, Policy, PolicyStep, RecedingHorizonController, subsystem_controllers
from ._noise import ControlNoise
from ._path_integral import PathIntegralEstimator, path_integral_estimate
from ._recording import RecordedDesirability, TeamRecording
from ._rollout import Rollouts, euler_maruyama_step, sample_rollouts
from ._team import TeamDynamics

__all__ = [
    "BlendedPolicy", "ComposedFinalCost", "ComposedPolicy", "ControlAffineSDE", "ControlNoise", "DesirabilityEstimate",
    "DesirabilityModel", "DistanceFinalCost", "GoalDistanceCost", "GradientDesirability", "LinearSDE", "PairDistanceCost",
    "PathIntegralEstimator", "Policy", "PolicyStep", "QuadraticCost", "QuadraticFinalCost",
    "RecedingHorizonController", "RecordedDesirability", "Rollouts", "SumCost", "TargetDistanceFinalCost", "TeamDynamics",
    "TeamRecording", "TeamTrajectory", "compose_estimate", "effective_sample_size",
    "euler_maruyama_step", "member_positions", "path_cost", "path_integral_estimate", "run_team",
    "sample_rollouts", "subsystem_controllers",
]
