"""A tiny version of the paper's Example 2 team (3 unicycles, edges 1–2, 2–3) for closed-loop tests."""

from functools import partial

import torch

from torch_lsoc._graph import AgentGraph
from torch_lsoc.continuous import DistanceFinalCost, subsystem_controllers
from torch_lsoc.models import Unicycle, UnicycleTeam

from .oracles import F64

GRAPH = AgentGraph(3, [(1, 2), (2, 3)])
STARTS = torch.tensor([[10, 10, 0.3, 0], [10, 30, 0.3, 0], [10, 20, 0.3, 0]], dtype=F64)
TARGETS = torch.tensor([[35.0, 28.0], [35.0, 14.0]], dtype=F64)
GOAL = torch.tensor([35.0, 20.0], dtype=F64)


def costs(task_targets):
    """Paper running costs (goal term at the new target for every task, so Theorem 2 applies) and final costs."""
    team = UnicycleTeam.build(GRAPH, STARTS, GOAL, task_targets, pairs=[(1, 2)], final_cost=partial(DistanceFinalCost, scale=10.0))
    return team.running, team.final


def controllers(task_targets, seed, log_weights=None, task=0, n_rollouts=64, horizon=8, final_time=None, warm_start=True):
    running, final = costs(task_targets)
    return subsystem_controllers(GRAPH, Unicycle(), running, final,
                                 torch.tensor([1.0, 0.5], dtype=F64), lam=5.0, horizon=horizon, dt=0.1,
                                 n_rollouts=n_rollouts, log_weights=log_weights, task=task, final_time=final_time,
                                 warm_start=warm_start, generator=torch.Generator().manual_seed(seed))
