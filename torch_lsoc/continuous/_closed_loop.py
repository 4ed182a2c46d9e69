"""Closed-loop execution of a team of ``N`` agents on an :class:`~torch_lsoc._graph.AgentGraph`.

At each control step every agent ``j`` asks its policy for its subsystem's joint control from the
subsystem's joint state, keeps its own block, and all agents move at once under the plant's
physical disturbance (separate from every controller's model noise). Shapes: ``n`` steps, ``E``
parallel episodes (optional leading batch), ``N`` agents, ``nx_a``/``nu_a`` per-agent dims.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from .._graph import AgentGraph
from .._validate import check_compatible, check_dtype, check_finite, check_positive_float, check_positive_int, noise_matrix
from ._dynamics import ControlAffineSDE
from ._mpc import Policy
from ._recording import TeamRecording
from ._rollout import euler_maruyama_step


@dataclass(frozen=True)
class TeamTrajectory:
    """A team run.

    Attributes:
        times: ``(n+1,)``.
        states: ``(n+1, *E, N, nx_a)``.
        controls: ``(n, *E, N, nu_a)`` each agent's own applied control (its block of the joint one).
        joint_controls: ``{agent j: (n, *E, nu_j)}`` the joint control agent ``j`` computed.
        log_z: ``(n, *E, N)`` each agent's subsystem ``log Ẑ`` of the executed task.
        ess: ``(n, *E, N)`` effective sample sizes (NaN where the policy does not sample).
        subsystems: ``{agent j: member ids}``.
        plant_noise: ``(n, *E, N, nu_a)`` the standard-normal increments of the plant's disturbance.
    """

    times: Tensor
    states: Tensor
    controls: Tensor
    joint_controls: dict[int, Tensor]
    log_z: Tensor
    ess: Tensor
    subsystems: dict[int, tuple[int, ...]]
    plant_noise: Tensor

    def subsystem_states(self, agent: int) -> Tensor:
        """Joint states of agent ``j``'s subsystem: ``(n+1, *E, nx_j)``."""
        members = torch.tensor(self.subsystems[agent], device=self.states.device) - 1
        return self.states.index_select(-2, members).flatten(-2)

    def recording(self, episode: int | None = None, **meta) -> TeamRecording:
        """The time-indexed joint controls and ``log Ẑ`` for offline composition.

        ``episode`` picks one of ``E`` parallel episodes (required when there are several).
        """
        batched = self.states.ndim == 4
        if batched and episode is None:
            raise ValueError(f"this run has {self.states.shape[1]} parallel episodes: pass episode=")
        pick = (lambda v: v[:, episode]) if batched else (lambda v: v)
        agents = sorted(self.joint_controls)
        return TeamRecording(
            times=self.times[:-1].clone(),
            controls={a: pick(self.joint_controls[a]).clone() for a in agents},
            log_z={a: pick(self.log_z)[..., a - 1].clone() for a in agents},
            meta=dict(meta),
            plant_noise=pick(self.plant_noise).clone(),
        )


def run_team(
    graph: AgentGraph,
    agent_dynamics: ControlAffineSDE,
    policies: Mapping[int, Policy],
    x0: Tensor,
    *,
    dt: float,
    n_steps: int,
    disturbance,
    t0: float = 0.0,
    generator: torch.Generator | None = None,
    plant_noise: Tensor | None = None,
    reset: bool = True,
) -> TeamTrajectory:
    """Run the team in closed loop for ``n_steps`` control steps of length ``dt``.

    Args:
        graph: ``N`` agents; agent ``j``'s subsystem is ``graph.subsystem(j)``.
        agent_dynamics: one agent's plant model ``(…, nx_a)`` (e.g. :class:`torch_lsoc.models.Unicycle`).
        policies: ``{agent j: policy of its subsystem}``; each acts on ``(*E, nx_j)`` joint states.
        x0: ``(N, nx_a)`` or ``(E, N, nx_a)`` start states.
        disturbance: the plant's noise ``σ_p`` in the control channels, ``(nu_a,)`` (may be zero)
            or ``(nu_a, nu_a)``; the paper's is ``(0.05, 0.025)``.
        generator: the plant noise source, separate from the controllers' generators, so a run can
            be replayed under the same disturbance.
        plant_noise: ``(n_steps, *E, N, nu_a)`` standard-normal increments to use instead of drawing
            them from ``generator``: another run's :attr:`TeamTrajectory.plant_noise` replays it
            under the same disturbance realisation (common random numbers).
        reset: reset every policy first (drops warm starts from a previous episode).

    Raises:
        ValueError / TypeError: bad shapes, missing policies, non-finite start states,
        ``dt ≤ 0``, ``n_steps ≤ 0``, a negative disturbance, mixed dtypes/devices; RuntimeError
        when the state stops being finite (naming the step and agents).
    """
    dt, t0 = check_positive_float("dt", dt), float(t0)
    n_steps = check_positive_int("n_steps", n_steps)
    check_dtype("x0", x0)
    N, nx_a, nu_a = graph.n_agents, agent_dynamics.nx, agent_dynamics.nu
    if x0.ndim not in (2, 3) or x0.shape[-2:] != (N, nx_a):
        raise ValueError(f"x0 must have shape (N, nx_a) = ({N}, {nx_a}) or (E, N, nx_a), got {tuple(x0.shape)}")
    check_finite("x0", x0)
    check_compatible(x0=x0, agent_dynamics=agent_dynamics)
    missing = [a for a in graph.agents if a not in policies]
    if missing:
        raise ValueError(f"no policy for agents {missing}: run_team needs one per agent")
    subsystems = graph.subsystems()
    for agent, members in subsystems.items():
        policy = policies[agent]
        expected = (len(members) * nx_a, len(members) * nu_a)
        got = (getattr(policy, "nx", None) or expected[0], policy.nu)
        if got != expected:
            raise ValueError(
                f"agent {agent}'s subsystem {members} has joint (nx, nu) = {expected}, but its policy has {got}"
            )
        if reset:
            policy.reset()
    sigma_p = noise_matrix("disturbance", disturbance, nu_a, x0.dtype, x0.device, allow_zero=True)

    batch = x0.shape[:-2]
    index = {a: torch.tensor(m, device=x0.device) - 1 for a, m in subsystems.items()}
    own = {a: m.index(a) for a, m in subsystems.items()}
    states = x0.new_empty(n_steps + 1, *x0.shape)
    controls = x0.new_empty(n_steps, *batch, N, nu_a)
    log_z = x0.new_empty(n_steps, *batch, N)
    ess = x0.new_full((n_steps, *batch, N), math.nan)
    joint = {a: x0.new_empty(n_steps, *batch, len(m) * nu_a) for a, m in subsystems.items()}
    shape = (n_steps, *batch, N, nu_a)
    if plant_noise is None:
        plant_noise = torch.randn(shape, generator=generator, dtype=x0.dtype, device=x0.device)
    else:
        check_compatible(x0=x0, plant_noise=plant_noise)
        if tuple(plant_noise.shape) != shape:
            raise ValueError(f"plant_noise must have shape (n_steps, *E, N, nu_a) = {shape}, got {tuple(plant_noise.shape)}")
        check_finite("plant_noise", plant_noise)
    disturbance_velocity = plant_noise @ sigma_p.T / math.sqrt(dt)
    # In float64, as each step's time t0 + n*dt handed to the policies below, then rounded once:
    # float32 times made from a rounded dt land an ulp off those (a replay looking a step's time up
    # in its recording then found the step before).
    times = (t0 + dt * torch.arange(n_steps + 1, dtype=torch.float64)).to(x0)
    x = x0
    states[0] = x
    for n in range(n_steps):
        t = t0 + n * dt
        for agent in graph.agents:
            step = policies[agent].act(x.index_select(-2, index[agent]).flatten(-2), t)
            joint[agent][n] = step.control
            controls[n, ..., agent - 1, :] = step.control.unflatten(-1, (-1, nu_a))[..., own[agent], :]
            log_z[n, ..., agent - 1] = step.log_z
            if step.ess is not None:
                ess[n, ..., agent - 1] = step.ess
        x = euler_maruyama_step(agent_dynamics, x, t, controls[n] + disturbance_velocity[n], dt)
        if not bool(torch.isfinite(x).all()):
            bad = sorted({int(i) + 1 for i in (~torch.isfinite(x)).nonzero()[:, -2].tolist()})
            raise RuntimeError(f"the team state became non-finite at step {n + 1} (t = {t + dt:g}) for agents {bad}")
        states[n + 1] = x
    return TeamTrajectory(times, states, controls, joint, log_z, ess, subsystems, plant_noise)


def path_cost(states: Tensor, controls: Tensor, dt: float, running_cost=None, control_weight=None, final_cost=None, t0: float = 0.0) -> Tensor:
    """Cost of executed paths by the left-point rule: ``Σ_n (q(x_n, t_n) + ½ u_nᵀ R u_n) dt + h(x_n)``.

    Args:
        states: ``(n+1, *E, nx)``; controls: ``(n, *E, nu)``.
        running_cost: ``q (*, nx) -> (*)`` or ``None``; control_weight: ``R (nu, nu)`` or ``None``.
        final_cost: ``h (*, nx) -> (F, *)`` or ``None``.
    Returns:
        ``(F, *E)`` with a final cost, else ``(1, *E)``.
    """
    dt = check_positive_float("dt", dt)
    if states.ndim < 2 or controls.ndim != states.ndim or states.shape[0] != controls.shape[0] + 1 \
            or states.shape[1:-1] != controls.shape[1:-1]:
        raise ValueError(f"states must be (n+1, *E, nx) for controls (n, *E, nu): got {tuple(states.shape)} and {tuple(controls.shape)}")
    check_compatible(states=states, controls=controls, control_weight=control_weight)
    nu = controls.shape[-1]
    if control_weight is not None and tuple(control_weight.shape) != (nu, nu):
        raise ValueError(f"control_weight R must be (nu, nu) = ({nu}, {nu}) for the controls, got {tuple(control_weight.shape)}")
    total = states.new_zeros(states.shape[1:-1])
    for n in range(controls.shape[0]):
        if running_cost is not None:
            total = total + running_cost(states[n], t0 + n * dt) * dt
    if control_weight is not None:
        total = total + 0.5 * dt * ((controls @ control_weight) * controls).sum((0, -1))
    if final_cost is None:
        return total.unsqueeze(0)
    return total + final_cost(states[-1])
