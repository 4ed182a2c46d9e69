"""torch_lsoc: linearly solvable optimal control of networked multi-agent systems, in PyTorch.

Shape vocabulary (every docstring uses it): ``F`` tasks, ``K`` rollouts, ``T`` steps, ``N``
agents, ``S`` states of one agent, ``(S_1..S_k)`` joint state of a subsystem, ``nx``/``nu``
state/control dimensions, ``B`` any leading batch. The library stores ``log_z``, never ``Z``.
"""

from . import continuous, discrete, models
from ._allocator import keep_freed_memory
from ._compose import (
    compose_controls,
    compose_final_cost,
    compose_log_z,
    kernel_log_weights,
    kernel_weights,
    log_mixing_weights,
    mixing_weights,
    one_hot_log_weights,
)
from ._graph import AgentGraph

__all__ = [
    "AgentGraph",
    "compose_controls",
    "compose_final_cost",
    "compose_log_z",
    "continuous",
    "discrete",
    "kernel_log_weights",
    "keep_freed_memory",
    "kernel_weights",
    "log_mixing_weights",
    "mixing_weights",
    "models",
    "one_hot_log_weights",
]
__version__ = "0.1.0"
