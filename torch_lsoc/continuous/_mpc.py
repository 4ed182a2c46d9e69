"""Receding-horizon policies for one subsystem: sampled online, or composed from a desirability model.

Shapes: ``B`` any batch of states (e.g. ``E`` parallel episodes), ``T`` horizon, ``nu`` control dim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from .._compose import check_log_weights, compose_log_z
from .._validate import as_float
from ._composition import compose_estimate_trusted
from ._estimate import DesirabilityEstimate, DesirabilityModel
from ._noise import ControlNoise
from ._path_integral import PathIntegralEstimator
from ._team import TeamDynamics


@dataclass(frozen=True)
class PolicyStep:
    """What a subsystem's policy decided at one control step.

    Attributes:
        control: ``(*B, nu)`` joint control of the subsystem (its central agent applies its own block).
        log_z: ``(*B,)`` ``log Ẑ`` of the task being executed at the current state and time.
        ess: ``(*B,)`` effective sample size, or ``None`` for policies that do not sample.
        components: the component estimate it was computed from (``F`` tasks).
    """

    control: Tensor
    log_z: Tensor
    ess: Tensor | None
    components: DesirabilityEstimate


class Policy(Protocol):
    nu: int

    def reset(self) -> None: ...

    def act(self, x: Tensor, t: float) -> PolicyStep:
        """``x (*B, nx)`` at time ``t`` -> :class:`PolicyStep` with ``control (*B, nu)``."""
        ...


class RecedingHorizonController:
    """MPPI-style receding-horizon path-integral control of one subsystem.

    At every call it samples ``K`` rollouts around its plan (one shared proposal for all ``F``
    tasks), estimates every task, applies the first step of the executed task's plan and keeps the
    rest, shifted by one step and padded with zero, as the next proposal (warm start). A plan
    shorter than the next call's window (one shortened near ``final_time``, then a call at an
    earlier time without :meth:`reset`) is padded with zeros to it.

    Without ``final_time`` the window is receding: the final cost is charged ``T`` steps ahead.
    With ``final_time`` (the paper's finite-horizon problem, final cost at ``t_f``) the window is
    ``min(T, steps left to t_f)``: it recedes until ``t_f`` is within reach, then shrinks to end there.

    Args:
        estimator: samples the subsystem's ``F`` tasks.
        log_weights: ``(F,)`` log task weights: execute the Theorem 2 composite of all ``F`` tasks,
            computed online from the shared rollouts. ``None``: execute task ``task`` alone.
        task: the task executed when ``log_weights`` is ``None``.
        final_time: optional fixed final time ``t_f`` of the task.
        warm_start: keep the shifted plan as the next proposal (MPPI's usual choice). ``False``
            samples every step around zero (the passive dynamics): no finite-sample noise carries
            over from one step's plan to the next, at the cost of exploring from scratch.
    """

    def __init__(self, estimator: PathIntegralEstimator, log_weights: Tensor | None = None, task: int = 0,
                 final_time: float | None = None, warm_start: bool = True):
        self.estimator = estimator
        self.nx, self.nu, self.horizon = estimator.nx, estimator.nu, estimator.horizon
        sigma = estimator.noise.sigma
        self.log_weights = None if log_weights is None else check_log_weights(log_weights, estimator.n_tasks, sigma.dtype, sigma.device)
        if self.log_weights is None and not 0 <= task < estimator.n_tasks:
            raise ValueError(f"task must be in 0..{estimator.n_tasks - 1}, got {task}")
        self.task = task
        self.final_time = None if final_time is None else float(final_time)
        if self.final_time is not None and not math.isfinite(self.final_time):
            raise ValueError(f"final_time must be a finite time or None, got {self.final_time}")
        self.warm_start = bool(warm_start)
        self.plan: Tensor | None = None

    def reset(self) -> None:
        """Forget the warm start (call between episodes)."""
        self.plan = None

    def window(self, t: float) -> int:
        """Steps of the rollouts at time ``t``: ``T``, or fewer when ``final_time`` is closer (the
        steps left, rounded, at least one). ``ValueError`` at or past ``final_time``: the task is
        over there, and a window past it would charge the final cost at another time."""
        if self.final_time is None:
            return self.horizon
        if t >= self.final_time:
            raise ValueError(f"t = {t} is at or past the task's final_time {self.final_time}: no step of the task is left (reset the episode)")
        left = round((self.final_time - t) / self.estimator.dt)
        return max(1, min(self.horizon, left))

    def act(self, x: Tensor, t: float) -> PolicyStep:
        t = self.estimator.check_time(t)  # before the window, which rounds the steps left to final_time
        batch, steps = x.shape[:-1], self.window(t)
        if self.plan is None or self.plan.shape[1:-1] != batch or not self.warm_start:
            self.plan = x.new_zeros(self.horizon, *batch, self.nu)
        elif self.plan.shape[0] < steps:  # a call earlier than the last one, as a new episode without reset()
            self.plan = torch.cat((self.plan, self.plan.new_zeros(steps - self.plan.shape[0], *self.plan.shape[1:])))
        self.plan = self.plan[:steps]
        # The plan is this controller's own (zeros, or its last estimate shifted): no need to check it.
        components = self.estimator._estimate(x, t, self.plan, steps, check_proposal=False)
        if self.log_weights is not None:
            executed = compose_estimate_trusted(components, self.log_weights)
        else:
            executed = components if components.n_tasks == 1 else components.task(self.task)
        plan = executed.control_sequence[0]
        self.plan = torch.cat((plan[1:], torch.zeros_like(plan[:1])))
        return PolicyStep(plan[0], executed.log_z[0], executed.ess[0], components)


class ComposedPolicy:
    """Theorem 2's composite of a desirability model's ``F`` tasks, with no new rollouts.

    With :class:`~torch_lsoc.continuous._recording.RecordedDesirability` it is the paper's offline
    mode; a learned ``log_z_θ`` model can stand in for the recording.

    Args:
        model: gives ``log_z (F, *B)`` and ``control (F, *B, nu)`` at ``(x, t)``.
        log_weights: ``(F,)`` log task weights; numbers take the dtype and device of the model's estimates.
    """

    def __init__(self, model: DesirabilityModel, log_weights: Tensor):
        self.model = model
        self.nu = model.nu
        self.nx = getattr(model, "nx", None)
        # Numbers are kept in float64 and cast to the estimates' dtype and device at the first step
        # (a model need not say its dtype before it estimates).
        self._numbers = not (isinstance(log_weights, Tensor) and log_weights.is_floating_point())
        self._given = check_log_weights(torch.as_tensor(log_weights, dtype=torch.float64) if self._numbers else log_weights,
                                        model.n_tasks)
        self.log_weights = self._given

    def reset(self) -> None:
        """Stateless; present for the :class:`Policy` protocol."""

    def _estimate(self, x: Tensor, t: float) -> DesirabilityEstimate:
        """The model's estimate at ``(x, t)``, with :attr:`log_weights` in its dtype and device where they came as numbers."""
        components = self.model.estimate(x, t)
        log_z = components.log_z
        if self._numbers and (self.log_weights.dtype, self.log_weights.device) != (log_z.dtype, log_z.device):
            self.log_weights = self._given.to(log_z)
        return components

    def act(self, x: Tensor, t: float) -> PolicyStep:
        components = self._estimate(x, t)
        executed = compose_estimate_trusted(components, self.log_weights)
        return PolicyStep(executed.control[0], executed.log_z[0], None if executed.ess is None else executed.ess[0], components)


class BlendedPolicy(ComposedPolicy):
    """The constant kernel-weight blend ``u = Σ_f w̃_f u^f(x, t)`` of a model's ``F`` feedback controls.

    Unlike :class:`ComposedPolicy` the mixing does not follow the components' desirabilities: it
    is ``w̃`` at every state and time (with recordings, ``RecordedDesirability(desirability="equal")``
    in a :class:`ComposedPolicy` gives the same). The step's ``log_z`` is Theorem 2's composite
    ``logsumexp_f(log w̃_f + log Z^f)`` at the state, the desirability of the composed final cost.

    Args:
        model: gives ``log_z (F, *B)`` and ``control (F, *B, nu)`` at ``(x, t)``.
        log_weights: ``(F,)`` log task weights ``log w̃``.
    """

    def act(self, x: Tensor, t: float) -> PolicyStep:
        components = self._estimate(x, t)
        # The composite's log_z alone (its control, plan and ESS would be thrown away); as_float
        # refuses log-weights of another dtype, as the composite estimate did.
        log_weights = as_float("log_weights", self.log_weights, components.log_z.dtype, components.log_z.device)
        weights = torch.softmax(log_weights, 0).reshape(-1, *(1,) * (components.control.ndim - 1))
        control = (weights * components.control).sum(0)
        return PolicyStep(control, compose_log_z(components.log_z, log_weights, checked=True), None, components)


def subsystem_controllers(graph, agent_dynamics, running_costs, final_costs, noise_sigma, lam: float = 1.0, *,
                          horizon: int, dt: float, n_rollouts: int, log_weights=None, task: int = 0,
                          final_time: float | None = None, warm_start: bool = True,
                          generator: torch.Generator | None = None, compile: bool = False) -> dict[int, RecedingHorizonController]:
    """One :class:`RecedingHorizonController` per agent ``j`` of ``graph``, on its subsystem's joint model.

    Args:
        graph: the :class:`~torch_lsoc._graph.AgentGraph`.
        agent_dynamics: one agent's model; subsystem ``j`` stacks it over ``graph.subsystem(j)``.
        running_costs, final_costs: ``{agent j: q_j}`` and ``{agent j: h_j}`` on the joint state.
        noise_sigma: one agent's model noise ``(nu_a,)`` (or one number for every channel), repeated for every member; numbers take the
            dtype and device of ``agent_dynamics`` (of the final costs where the model holds no tensors).
        log_weights: ``{agent j: (F,)}`` to execute each subsystem's composite online, or ``None``.
        final_time: the tasks' fixed final time (see :class:`RecedingHorizonController`), or ``None``.
        warm_start: see :class:`RecedingHorizonController`.
        compile: see :class:`~torch_lsoc.continuous._path_integral.PathIntegralEstimator` (one fixed
            window, without ``final_time``, is where it pays off).
    """
    for name, given in (("final_costs", final_costs), ("log_weights", log_weights)):
        missing = [a for a in graph.agents if given is not None and a not in given]
        if missing:
            raise ValueError(f"{name} has no entry for agents {missing}: one per agent j of the graph")
    like = agent_dynamics if getattr(agent_dynamics, "dtype", None) is not None else next(iter(final_costs.values()), None)
    sigma = as_float("noise_sigma", noise_sigma, getattr(like, "dtype", None), getattr(like, "device", None))
    nu = agent_dynamics.nu
    if sigma.ndim == 0:  # one number for every channel
        sigma = sigma.expand(nu)
    if sigma.shape != (nu,):
        # Caught here, not as the stacked model's "noise has nu = 2 ... dynamics has nu = 4", which does not say why.
        raise ValueError(f"noise_sigma must give one agent's model noise, one value per control channel (nu = {nu}), got {sigma.tolist()}")
    controllers = {}
    for agent, members in graph.subsystems().items():
        noise = ControlNoise(sigma.repeat(len(members)), lam)
        estimator = PathIntegralEstimator(
            TeamDynamics.replicate(agent_dynamics, len(members)), noise, final_costs[agent], horizon=horizon, dt=dt,
            n_rollouts=n_rollouts, running_cost=running_costs.get(agent), generator=generator, compile=compile,
        )
        controllers[agent] = RecedingHorizonController(
            estimator, None if log_weights is None else log_weights[agent], task, final_time, warm_start)
    return controllers
