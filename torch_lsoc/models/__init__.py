"""Models a user picks from, built on the core: grid worlds and grid teams with their cost terms
and target kernel (discrete time), the unicycle and a unicycle team with the paper's costs
(continuous time).

Shapes: ``N`` agents, ``S`` cells of one grid agent, ``(S_1..S_k)`` joint state of a subsystem,
``F`` tasks, ``M`` members of a subsystem.
"""

from ._grid import GridWorld
from ._grid_team import GridObstacleCost, GridPairDistanceCost, GridTeam, Subsystem, TargetKernel
from ._unicycle import Unicycle
from ._unicycle_team import UnicycleTeam

__all__ = ["GridObstacleCost", "GridPairDistanceCost", "GridTeam", "GridWorld", "Subsystem", "TargetKernel", "Unicycle", "UnicycleTeam"]
