"""Discrete-time LSOC: first-exit LMDPs, factorial joint operators, solvers, policies, simulation.

Shapes: ``F`` tasks, ``(S_1..S_k)`` joint state of a subsystem, ``B`` a batch of joint states,
``E`` episodes, ``T`` steps, ``N`` agents.
"""

from ._basis import WeightFit, basis_log_weights, boundary_basis_costs, compose_basis, fit_weights, nnls, solve_basis
from ._evaluate import PolicyValue, evaluate_matrix_policy, evaluate_policy
from ._expectation import log_gain
from ._io import SolvedComponents, write_atomic
from ._passive import KroneckerPassive, PassiveFactor
from ._policy import JointControl, composite_joint_control, joint_control, local_control
from ._problem import FirstExitProblem, check_lam, make_problem
from ._simulate import SubsystemPolicy, TeamTrajectory, run_team
from ._solve import METHODS, Solution, check_options, solve
from ._stencil import GridStencil

__all__ = [
    "FirstExitProblem",
    "GridStencil",
    "JointControl",
    "KroneckerPassive",
    "METHODS",
    "PassiveFactor",
    "PolicyValue",
    "Solution",
    "SolvedComponents",
    "SubsystemPolicy",
    "TeamTrajectory",
    "WeightFit",
    "basis_log_weights",
    "boundary_basis_costs",
    "check_lam",
    "check_options",
    "compose_basis",
    "composite_joint_control",
    "evaluate_matrix_policy",
    "evaluate_policy",
    "fit_weights",
    "joint_control",
    "local_control",
    "log_gain",
    "make_problem",
    "nnls",
    "run_team",
    "solve",
    "solve_basis",
    "write_atomic",
]
