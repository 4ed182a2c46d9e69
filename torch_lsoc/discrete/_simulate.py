"""Batched simulation of a team of agents, each acting on its own local marginal (docs/discrete_experiment.md).

At every step each agent that is not frozen samples its next state from its local control
``u_j(x'_j|x̄_j)`` given its subsystem's joint state; all agents move at once. An agent freezes
for good the first time its own subsystem's joint state is on that subsystem's boundary (paying
that subsystem's final cost). Episode cost per agent: its subsystem's running cost plus
``λ log(u_j(x'_j|x̄_j) / p_j(x'_j|x_j))`` per step taken, plus the final cost when it freezes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import check_like, is_integer
from ._passive import KroneckerPassive
from ._policy import joint_control
from ._problem import check_lam


@dataclass(frozen=True)
class SubsystemPolicy:
    """What agent ``central`` needs to act: its subsystem and the policy's ``log_z``.

    Attributes:
        members: agent ids in joint-axis order (``central`` among them).
        passive, q, boundary: the subsystem's joint problem, state shape ``(S_1..S_k)``.
        log_z: ``(S_1..S_k)`` the desirability whose policy is followed (solved or composite): one
            task, ``log_z[f]`` of a batched solve.
        final_cost: ``(S_1..S_k)`` the final cost charged when the central agent freezes.
    """

    central: int
    members: tuple[int, ...]
    passive: KroneckerPassive
    q: Tensor
    boundary: Tensor
    log_z: Tensor
    final_cost: Tensor


@dataclass(frozen=True)
class TeamTrajectory:
    """A team run: ``E`` episodes of ``N`` agents, ``T`` steps (the discrete counterpart of
    :class:`torch_lsoc.continuous.TeamTrajectory`, with the same time-first ``states``).

    Attributes:
        states: ``(T+1, E, N)`` state index of every agent at every step.
        costs: ``(E, N)`` episode cost of every agent.
        freeze_steps: ``(E, N)`` step at which each agent froze (``-1``: never).
        success: ``(E,)`` every agent frozen on its target state.
    """

    states: Tensor
    costs: Tensor
    freeze_steps: Tensor
    success: Tensor

    @property
    def total_costs(self) -> Tensor:
        """``(E,)`` team cost (sum over agents)."""
        return self.costs.sum(1)


def _check_members(j: int, pol: SubsystemPolicy, n_agents: int) -> None:
    """``policies[j]`` acts for agent ``j``: distinct member ids in ``1..N``, ``j`` among them, one
    axis of ``q`` each."""
    members = tuple(pol.members)
    if pol.central != j:
        raise ValueError(f"policies[{j}] is the policy of agent {pol.central}: its central agent must be {j}")
    if not all(is_integer(a) and 1 <= a <= n_agents for a in members) or len(set(members)) != len(members):
        raise ValueError(f"policies[{j}].members must be distinct agent ids in 1..{n_agents}, got {list(members)}")
    if j not in members:
        raise ValueError(f"policies[{j}].members {list(members)} must include its central agent {j}")
    if pol.q.ndim != len(members):
        raise ValueError(f"policies[{j}] has {len(members)} members {list(members)}, but its q is {tuple(pol.q.shape)}: one axis per member")


def _check_shapes(j: int, pol: SubsystemPolicy) -> None:
    """``policies[j]``'s passive operator and boundary have its ``q``'s state shape."""
    shape = tuple(pol.q.shape)
    if tuple(pol.passive.state_shape) != shape:
        raise ValueError(f"policies[{j}].passive has the state shape {tuple(pol.passive.state_shape)}, but its q is {shape}")
    if pol.boundary.dtype != torch.bool or tuple(pol.boundary.shape) != shape:
        raise ValueError(f"policies[{j}].boundary must be a bool mask of shape {shape}, got {pol.boundary.dtype} {tuple(pol.boundary.shape)}")


def _joint_index(positions: Tensor, members: tuple[int, ...]) -> tuple[Tensor, ...]:
    return tuple(positions[:, a - 1] for a in members)


def run_team(
    policies: Mapping[int, SubsystemPolicy],
    x0: Tensor,
    targets: Tensor,
    *,
    episodes: int | None = None,
    max_steps: int = 50,
    lam: float = 1.0,
    generator: torch.Generator | None = None,
) -> TeamTrajectory:
    """Run the team from ``x0``, as :func:`torch_lsoc.continuous.run_team` does in continuous time.

    Args:
        policies: ``{agent j: its SubsystemPolicy}`` for agents ``1..N``.
        x0: ``(N,)`` or ``(E, N)`` start state indices (agent ``a`` at position ``a - 1``).
        targets: ``(N,)`` target state indices: success means every agent froze there.
        episodes: ``E`` parallel episodes of an ``(N,)`` start (default 1; with ``(E, N)`` starts
            it is ``E``).
        max_steps: episodes are first-exit: an agent stops when it freezes, and the run ends when
            every agent has frozen or after ``max_steps`` steps.
        lam: ``λ`` of the KL term in the episode cost (finite and positive): the ``λ`` the
            policies were solved with.
        generator: the source of the sampled moves, drawn by agent in id order whatever the
            order of ``policies``.
    """
    if x0.ndim not in (1, 2):
        raise ValueError(f"x0 must have shape (N,) or (E, N), got {tuple(x0.shape)}")
    n_agents = x0.shape[-1]
    if episodes is None:
        episodes = 1 if x0.ndim == 1 else x0.shape[0]
    elif x0.ndim == 2 and episodes != x0.shape[0]:
        raise ValueError(f"episodes={episodes} but x0 holds {x0.shape[0]} episodes' starts")
    if sorted(policies) != list(range(1, n_agents + 1)):
        raise ValueError(f"need one SubsystemPolicy per agent 1..{n_agents}, got {sorted(policies)}")
    if targets.shape != (n_agents,):
        raise ValueError(f"targets must have shape (N,) = ({n_agents},), got {tuple(targets.shape)}")
    if episodes < 1 or max_steps < 0:
        raise ValueError(f"need episodes >= 1 and max_steps >= 0, got {episodes}, {max_steps}")
    lam = check_lam(lam)
    for j, pol in policies.items():
        _check_members(j, pol, n_agents)
        shape = tuple(pol.q.shape)
        for name in ("log_z", "final_cost"):
            value = getattr(pol, name)
            if tuple(value.shape) != shape:
                raise ValueError(f"policies[{j}].{name} must have its subsystem's state shape {shape} (one task), got {tuple(value.shape)}")
            check_like(value, f"policies[{j}].{name}", pol.q.dtype, pol.q.device, f"policies[{j}].q")
    # Agents draw in id order: the same generator gives the same moves however the mapping was built.
    policies = {j: policies[j] for j in sorted(policies)}
    some = next(iter(policies.values()))
    dtype, device = some.q.dtype, some.q.device
    n_states, counted_in = {}, {}
    for j, pol in policies.items():
        for a, count in zip(pol.members, pol.q.shape, strict=True):
            if n_states.setdefault(a, count) != count:
                raise ValueError(f"agent {a} has {n_states[a]} states in subsystem {counted_in[a]} but {count} in subsystem {j}")
            counted_in.setdefault(a, j)
    for j, pol in policies.items():
        _check_shapes(j, pol)
    limit = torch.tensor([n_states[a] for a in range(1, n_agents + 1)], device=x0.device)
    for name, cells in (("x0", x0), ("targets", targets)):
        if cells.device != device:
            raise TypeError(f"{name} is on {cells.device}, but the policies are on {device}: build them there")
        if cells.is_floating_point() or cells.is_complex() or cells.dtype == torch.bool:
            raise TypeError(f"{name} must hold integer state indices, got {cells.dtype}")
        outside = (cells < 0) | (cells >= limit)
        if bool(outside.any()):
            index = tuple(int(i) for i in outside.nonzero()[0])
            raise ValueError(f"{name}{list(index)} = {int(cells[index])} is not a state of agent {index[-1] + 1} (0..{int(limit[index[-1]]) - 1})")
    positions = x0.long().expand(episodes, n_agents).clone()
    frozen = torch.zeros(episodes, n_agents, dtype=torch.bool, device=device)
    freeze_steps = torch.full((episodes, n_agents), -1, dtype=torch.long, device=device)
    costs = torch.zeros(episodes, n_agents, dtype=dtype, device=device)
    history = [positions.clone()]

    def freeze(step: int) -> None:
        for j, pol in policies.items():
            idx = _joint_index(positions, pol.members)
            newly = ~frozen[:, j - 1] & pol.boundary[idx]
            costs[:, j - 1] += torch.where(newly, pol.final_cost[idx], 0)
            freeze_steps[:, j - 1] = torch.where(newly, step, freeze_steps[:, j - 1])
            frozen[:, j - 1] |= newly

    freeze(0)
    for step in range(1, max_steps + 1):
        if bool(frozen.all()):
            break
        moved = positions.clone()
        for j, pol in policies.items():
            active = (~frozen[:, j - 1]).nonzero().squeeze(1)
            if active.numel() == 0:
                continue
            states = positions[active][:, [a - 1 for a in pol.members]]
            control = joint_control(pol.log_z, pol.passive, states)
            stuck = torch.isneginf(control.log_gain[0])
            if bool(stuck.any()):
                row = int(stuck.nonzero()[0, 0])
                raise ValueError(
                    f"agent {j} cannot move in episode {int(active[row])} at step {step}: its subsystem's joint state "
                    f"{states[row].tolist()} (agents {list(pol.members)}) has no successor with finite log_z, so no exit is "
                    f"reachable from it under policies[{j}].log_z"
                )
            axis = pol.members.index(j)
            local = control.local(axis)[0]
            choice = torch.multinomial(local.exp(), 1, generator=generator).squeeze(1)
            rows = torch.arange(active.numel(), device=device)
            kl_term = local[rows, choice] - control.log_passive[axis][rows, choice]
            costs[active, j - 1] += pol.q[tuple(states.T)] + lam * kl_term
            moved[active, j - 1] = control.successors[axis][rows, choice]
        positions = moved
        history.append(positions.clone())
        freeze(step)
    success = frozen.all(1) & (positions == targets).all(1)
    return TeamTrajectory(torch.stack(history), costs, freeze_steps, success)
