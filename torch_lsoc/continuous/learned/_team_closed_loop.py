"""The relative-entropy loss on the team's own closed loop: every agent on its own subsystem's value.

Each subsystem's value is first trained on its own model, where every member follows that value.
In the team each agent follows its own subsystem's value instead, and on the paper's
near-deterministic examples the path loss, trained further on any paths (the subsystem's own or
the team's), leaves controls that miss the targets by metres: the control is a slope of ``V``
that the path loss barely constrains. The loss here is the team's cost itself: ``B`` team paths
under the model noise, agent ``i`` applying its own part of ``u_i = −R⁻¹Bᵀ∇V_θ^i`` (task
``follows_b`` of subsystem ``i``'s value), with the graph kept to every network's parameters; each
subsystem ``j`` pays ``∫ (q_j + ½ u_jᵀ R u_j) dt + h_j`` on its members' part of the path, and the
sum over subsystems is minimised, gradients flowing through every agent's control. As in the
single-subsystem phase, each value's path loss on the same (detached) paths keeps its level,
which Theorem 2's weights need. Shapes: ``B`` paths, ``A`` agents, ``N`` steps, ``F`` tasks.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from ..._atomic import write_atomic
from ..._graph import AgentGraph
from ..._safe_load import load_checked
from ..._validate import check_compatible, check_positive_float, check_positive_int, grid_steps
from .._costs import check_running_cost
from .._dynamics import ControlAffineSDE
from .._gradient import lsoc_control
from .._noise import ControlNoise
from .._rollout import euler_maruyama_step
from .._team import TeamDynamics
from ._checkpoint import check_same_config, network_record, resume_mismatch
from ._losses import check_quadrature, path_loss, step_terms
from ._paths import TrainingPaths, own_paths
from ._team import subsystem_models
from ._training import TrainingDiverged, step_done

STATE_FORMAT = "torch_lsoc.team_closed_loop_state/1"


def team_closed_loop_costs(graph: AgentGraph, agent_dynamics: ControlAffineSDE, noise: ControlNoise, values: Mapping[int, object],
                           running: Mapping[int, object], x0: Tensor, *, dt: float, n_steps: int, follows: Tensor,
                           params: Mapping[int, Tensor] | None = None, generator: torch.Generator | None = None,
                           models: Mapping[int, tuple] | None = None) -> tuple[dict[int, Tensor], dict[int, TrainingPaths]]:  # fmt: skip
    """Simulate ``B`` team paths from ``x0 (B, A, nx_a)`` at ``t = 0`` under the model noise.

    Args:
        noise: one agent's model noise (every member's is the same).
        values: ``{agent j: subsystem j's value network}``; ``running``: ``{j: q_j}`` on the joint state.
        follows: ``(B,)`` the task each path follows; params: ``{j: (B, p)}`` for conditioned values.
        models: :func:`~._team.subsystem_models` of the team, where the caller has them already.
    Returns:
        ``{j: (B,)}`` each subsystem's cost along its members' part of the paths (differentiable
        in every network's parameters) and ``{j: TrainingPaths}`` those parts, detached.
    """
    members = graph.subsystems()
    if set(values) != set(members) or set(running) != set(members):
        raise ValueError(f"values and running need one entry per agent {sorted(members)}, got {sorted(values)} and {sorted(running)}")
    if not isinstance(x0, Tensor) or x0.ndim != 3:
        raise ValueError(f"x0 must be a (B, A, nx_a) tensor, got {tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__}")
    check_compatible(noise=noise.sigma, x0=x0)  # before the networks meet it, whose errors would not name x0
    B, A, nx_a = x0.shape
    if A != graph.n_agents or nx_a != agent_dynamics.nx or follows.shape != (B,):
        raise ValueError(f"x0 must be (B, A, nx_a) = (B, {graph.n_agents}, {agent_dynamics.nx}) and follows (B,), "
                         f"got {tuple(x0.shape)} and {tuple(follows.shape)}")
    nu_a = agent_dynamics.nu
    team = TeamDynamics.replicate(agent_dynamics, A)
    index = {j: [a - 1 for a in m] for j, m in members.items()}
    own = {j: index[j].index(j - 1) for j in members}  # agent j's place in its own subsystem
    models = subsystem_models(graph, agent_dynamics, noise) if models is None else models
    params = params or {}
    times = torch.arange(n_steps + 1, dtype=x0.dtype, device=x0.device) * dt
    z = torch.randn((n_steps, B, A * nu_a), generator=generator, dtype=x0.dtype, device=x0.device)
    noise_velocity = z @ (torch.block_diag(*[noise.sigma] * A).T / math.sqrt(dt))
    rows = torch.arange(B, device=x0.device)
    x = x0.flatten(1)
    states, controls = [x], []
    cost = {j: x.new_zeros(B) for j in members}
    for n in range(n_steps):
        t, agents_x = float(times[n]), x.view(B, A, nx_a)
        parts = []
        for j in members:
            xj = agents_x[:, index[j]].flatten(1)
            _, grad_v = values[j].value_and_grad_unchecked(xj, times[n], params.get(j), heads=follows)  # each path's own task's
            u = lsoc_control(-grad_v[0] / values[j].lam, xj, *models[j])
            parts.append(u.view(B, len(index[j]), nu_a)[:, own[j]])
        u = torch.stack(parts, 1)  # (B, A, nu_a): every agent's own control
        for j in members:
            uj = u[:, index[j]].flatten(1)
            step_cost = 0.5 * ((uj @ models[j][1].control_weight) * uj).sum(-1) + running[j](agents_x[:, index[j]].flatten(1), t)
            cost[j] = cost[j] + step_cost * dt
        x = euler_maruyama_step(team, x, t, u.flatten(1) + noise_velocity[n], dt)
        states.append(x)
        controls.append(u.flatten(1))
    agents_x = x.view(B, A, nx_a)
    for j in members:
        cost[j] = cost[j] + values[j].final_value(agents_x[:, index[j]].flatten(1), params.get(j))[follows, rows]
    S = torch.stack(states).detach().view(n_steps + 1, B, A, nx_a)
    U = torch.stack(controls).detach().view(n_steps, B, A, nu_a)
    Z = z.view(n_steps, B, A, nu_a)
    start = torch.zeros(B, dtype=torch.long, device=x0.device)
    paths = {j: TrainingPaths(S[:, :, index[j]].flatten(2), U[:, :, index[j]].flatten(2), Z[:, :, index[j]].flatten(2), times, start,
                              params.get(j), follows) for j in members}  # fmt: skip
    return cost, paths


@dataclass
class TeamClosedLoopHistory:
    """Per optimisation step: the summed loss, and per subsystem its cost term and path loss."""

    loss: list[float] = field(default_factory=list)
    cost: dict[int, list[float]] = field(default_factory=dict)
    residual: dict[int, list[float]] = field(default_factory=dict)
    seconds: float = 0.0


class TeamClosedLoopTrainer:
    """Trains every subsystem's value together on the team's closed-loop cost (see the module).

    Args:
        graph, agent_dynamics, noise: the team and one agent's model noise (``noise.lam`` the values' λ).
        values, running: ``{agent j: subsystem j's value}``, ``{j: q_j}``; the values are trained in place.
        starts: where the team paths start, a sampler of the stacked team state ``(A·nx_a)`` (e.g.
            :class:`~._sampling.GaussianStarts`); its start times are not used: every path starts at ``t = 0``.
        steps, paths, lr, lr_final, clip, dt: Adam with a cosine schedule from ``lr`` to ``lr_final``
            over ``steps`` steps of ``paths`` new team paths each, gradient norm clipped at ``clip``,
            time step ``dt`` (``t_f`` a multiple of it).
        quadrature: how the path-loss part integrates each step's ``dt`` term (:data:`~._losses.QUADRATURES`).
        tasks: for conditioned values, a sampler of one agent's task parameters ``(B, p_a)`` (each
            subsystem's are its members' repeated), or ``None`` (paths follow tasks ``b mod F``).
        checkpoint: a file for the training state (written atomically every ``checkpoint_every``
            steps and at the end); training resumes from it where it exists (see :meth:`resume`).
        callback: ``callback(step, record)`` after every step.
    """

    def __init__(self, graph: AgentGraph, agent_dynamics: ControlAffineSDE, noise: ControlNoise, values: Mapping[int, object],
                 running: Mapping[int, object], starts, *, steps: int, paths: int, lr: float, lr_final: float, clip: float, dt: float,
                 quadrature: str = "trapezoid", tasks=None, seed: int = 0, checkpoint: str | Path | None = None, checkpoint_every: int = 0,
                 callback: Callable[[int, dict], None] | None = None):  # fmt: skip
        self.graph, self.agent_dynamics, self.noise, self.values, self.running = graph, agent_dynamics, noise, dict(values), dict(running)
        for j, value in self.values.items():
            if abs(value.lam - noise.lam) > 1e-12 * noise.lam:
                raise ValueError(f"subsystem {j}'s value has lam = {value.lam}, the noise lam = {noise.lam}")
        t_final = {value.t_final for value in self.values.values()}
        if len(t_final) != 1:
            raise ValueError(f"the values must share one final time, got {sorted(t_final)}")
        (t_final,) = t_final
        self.steps, self.paths = check_positive_int("steps", steps), check_positive_int("paths", paths)
        self.dt, self.clip = check_positive_float("dt", dt), check_positive_float("clip", clip)
        self.quadrature = check_quadrature(quadrature)
        self.n_steps = grid_steps(t_final, self.dt, "dt")
        self.n_tasks = {value.n_tasks for value in self.values.values()}
        if len(self.n_tasks) != 1:
            raise ValueError(f"every subsystem's value must have the same number of tasks, got {sorted(self.n_tasks)}")
        (self.n_tasks,) = self.n_tasks
        self.starts, self.tasks, self.seed = starts, tasks, int(seed)
        self.lr, self.lr_final = check_positive_float("lr", lr), check_positive_float("lr_final", lr_final)
        self.members = graph.subsystems()
        if set(self.values) != set(self.members) or set(self.running) != set(self.members):
            raise ValueError(f"values and running need one entry per agent {sorted(self.members)}, got {sorted(self.values)} and {sorted(self.running)}")
        # Checked here, once: inside the loss a part of another dtype or size fails in a matmul, naming none.
        check_compatible(**{f"subsystem {j}'s value": v for j, v in self.values.items()},
                         **{f"subsystem {j}'s final cost": v.final_cost for j, v in self.values.items()}, noise=noise, agent_dynamics=agent_dynamics,
                         **{f"subsystem {j}'s running cost": q for j, q in self.running.items()}, starts=starts, tasks=tasks)
        stacked = graph.n_agents * agent_dynamics.nx
        if starts.nx != stacked:
            raise ValueError(f"starts give nx = {starts.nx} states, the team's stacked state has {graph.n_agents} × {agent_dynamics.nx} = {stacked}")
        self.models = subsystem_models(graph, agent_dynamics, noise)
        for j, value in self.values.items():
            if value.nx != self.models[j][0].nx:
                raise ValueError(f"subsystem {j}'s value takes nx = {value.nx}, its subsystem's joint state has nx = {self.models[j][0].nx}")
            check_running_cost(f"subsystem {j}'s running cost", self.running[j], value.x_mean.new_ones(2, value.nx))
            if (tasks is None) != (value.n_params == 0) or (tasks is not None and tasks.n_params * len(self.members[j]) != value.n_params):
                raise ValueError(f"subsystem {j}'s value takes p = {value.n_params} task parameters, its {len(self.members[j])} members' "
                                 f"tasks give {'none' if tasks is None else tasks.n_params * len(self.members[j])}")
        # Each parameter once: a network that serves two subsystems (a pair's are both {1, 2}) listed
        # twice would take two Adam steps per step and count twice in the clipped norm.
        self.parameters = list({id(p): p for value in self.values.values() for p in value.parameters()}.values())
        self.optimizer = torch.optim.Adam(self.parameters, lr=self.lr)
        self.schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=self.steps, eta_min=self.lr_final)
        device = next(iter(self.values.values())).device
        self.generator = torch.Generator(device=device).manual_seed(self.seed)
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.checkpoint_every, self.callback = int(checkpoint_every), callback
        self.step = 0
        self.history = TeamClosedLoopHistory(cost={j: [] for j in self.values}, residual={j: [] for j in self.values})

    def loss(self) -> tuple[Tensor, dict[int, float], dict[int, float]]:
        """The summed loss on a new batch of team paths, and per subsystem its cost and path-loss parts."""
        x0, _ = self.starts.sample(self.paths, self.generator)
        x0 = x0.view(self.paths, self.graph.n_agents, self.agent_dynamics.nx)
        follows = torch.arange(self.paths, device=x0.device) % self.n_tasks
        params = None
        if self.tasks is not None:
            drawn = self.tasks.sample(self.paths, self.generator)
            params = {j: drawn.repeat(1, len(m)) for j, m in self.members.items()}
        costs, paths = team_closed_loop_costs(self.graph, self.agent_dynamics, self.noise, self.values, self.running, x0, dt=self.dt,
                                              n_steps=self.n_steps, follows=follows, params=params, generator=self.generator,
                                              models=self.models)  # fmt: skip
        own = own_paths(follows, self.n_tasks)
        total, cost_part, residual_part = 0.0, {}, {}
        for j, value in self.values.items():
            cost = ((own * costs[j]).sum(1) / own.sum(1).clamp_min(1)).sum() / value.value_scale
            v, increments, final = step_terms(value, *self.models[j], self.running[j], paths[j], self.quadrature, own_only=True)
            residual, _ = path_loss("path", v, increments, final, own.unsqueeze(1) & paths[j].active, value.value_scale)
            total = total + cost + residual
            cost_part[j], residual_part[j] = cost.item(), residual.item()
        return total, cost_part, residual_part

    def config(self) -> dict:
        """What the training state depends on, beside the values and the problem (checked on resume)."""
        return {"steps": self.steps, "paths": self.paths, "lr": self.lr, "lr_final": self.lr_final, "clip": self.clip, "dt": self.dt,
                "quadrature": self.quadrature, "seed": self.seed, "conditioned": self.tasks is not None}  # fmt: skip

    def state(self) -> dict:
        # Each value as a checkpoint holds it (kind, architecture, weights, problem fingerprint): checked on resume.
        values = {str(j): network_record(v, *self.models[j], self.running[j]) for j, v in self.values.items()}
        return {"format": STATE_FORMAT, "config": self.config(), "step": self.step, "values": values,
                "optimizer": self.optimizer.state_dict(), "schedule": self.schedule.state_dict(),
                "generator": self.generator.get_state(), "history": vars(self.history)}  # fmt: skip

    def save(self) -> None:
        if self.checkpoint is not None:
            self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.checkpoint, lambda f: torch.save(self.state(), f))

    def resume(self) -> bool:
        """Load the checkpoint's state where there is one; ``True`` if it did.

        As :meth:`~._training.ValueTrainer.resume`, everything is checked before any value is
        touched: the configuration, and each value's kind, architecture, dtype and problem.
        """
        if self.checkpoint is None or not self.checkpoint.is_file():
            return False
        state = load_checked(self.checkpoint, "team closed-loop training state")
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError(f"{self.checkpoint} is not a torch_lsoc team closed-loop training state ({STATE_FORMAT}): "
                             "delete it to start the stage afresh")
        saved, ours = state["config"], self.config()
        check_same_config(self.checkpoint, saved, ours)
        if set(state["values"]) != {str(j) for j in self.values}:
            raise ValueError(f"{self.checkpoint} holds the values of subsystems {sorted(state['values'])}, not {sorted(self.values)}")
        for j, value in self.values.items():
            differs = resume_mismatch(state["values"][str(j)], value, *self.models[j], self.running[j])
            if differs is not None:
                raise ValueError(f"{self.checkpoint}: subsystem {j}'s value: {differs}")
        for j, value in self.values.items():
            value.load_state_dict(state["values"][str(j)]["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        self.generator.set_state(state["generator"])
        history = state["history"]
        self.history = TeamClosedLoopHistory(history["loss"], {int(j): v for j, v in history["cost"].items()},
                                             {int(j): v for j, v in history["residual"].items()}, history["seconds"])  # fmt: skip
        self.step = state["step"]
        return True

    def train(self, progress: bool = False) -> TeamClosedLoopHistory:
        """Run (or resume) to ``steps`` steps; raises :class:`TrainingDiverged` on a non-finite loss or gradient."""
        self.resume()
        started = time.perf_counter()
        bar = tqdm(total=self.steps, initial=self.step, desc="team closed loop", disable=not progress, file=sys.stderr)
        while self.step < self.steps:
            loss, cost, residual = self.loss()
            self.optimizer.zero_grad(set_to_none=True)
            if torch.isfinite(loss):
                loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.parameters, self.clip)
            if not (torch.isfinite(loss) and torch.isfinite(grad_norm)):
                kept = f"; the checkpoint {self.checkpoint} keeps the last good state" if self.checkpoint else ""
                raise TrainingDiverged(f"the team closed-loop loss became non-finite at step {self.step + 1} (loss {loss.item()}, "
                                       f"gradient norm {grad_norm.item()}){kept}; lower lr")
            self.optimizer.step()
            self.schedule.step()
            self.step += 1
            self.history.loss.append(loss.item())
            for j in self.values:
                self.history.cost[j].append(cost[j])
                self.history.residual[j].append(residual[j])
            if self.callback is not None:
                self.callback(self.step, {"loss": loss.item(), "cost": cost, "residual": residual, "grad_norm": grad_norm.item(),
                                          "lr": self.schedule.get_last_lr()[0]})  # fmt: skip
            started = step_done(self, bar, loss.item(), self.checkpoint_every, started)
        bar.close()
        self.history.seconds += time.perf_counter() - started
        self.save()
        return self.history
