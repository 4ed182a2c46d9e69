"""Training a learned value from the library's own batched rollouts; killable and resumable.

The only Python loops are over optimisation steps and (inside the rollouts) time steps. Every
``reuse`` optimisation steps a new batch of paths is simulated under the current network's
control plus exploration (:mod:`._paths`); each step minimises a path-space loss (:mod:`._losses`)
with Adam, a cosine learning-rate schedule and gradient-norm clipping. Then, with
``relative_entropy_steps``, a second phase minimises the closed loop's own expected cost (the
relative-entropy loss, :mod:`._relative_entropy`, plus the path loss on the same paths) with a fresh
Adam and its own cosine schedule. With a checkpoint path,
the whole training state is written atomically every ``checkpoint_every`` steps and at the end,
and a trainer given an existing checkpoint resumes from it: on the same device the resumed run
reproduces the uninterrupted one exactly (the random stream is part of the state).
"""

from __future__ import annotations

import math
import numbers
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from ..._validate import as_float, check_compatible, check_finite, check_positive_float, check_positive_int, grid_steps
from .._costs import check_running_cost
from ._checkpoint import check_same_config, read_checkpoint, resume_mismatch, save_checkpoint
from ._losses import LOSSES, check_quadrature, path_loss, step_terms
from ._paths import TrainingPaths, own_paths, sample_training_paths
from ._relative_entropy import closed_loop_costs, relative_entropy_loss
from ._sampling import describe, description_difference


@dataclass(frozen=True)
class TrainingConfig:
    """How a learned value is trained.

    Attributes:
        steps: optimisation steps; paths: paths per rollout batch; reuse: optimisation steps per
            batch (the identity holds for any recorded control, so a batch may serve several).
        dt: the training time step (``t_f`` must be a multiple of it).
        substeps: Euler steps of ``dt/substeps`` per training step in the path-loss phase's
            training paths (the network is evaluated every ``dt``; :mod:`._paths` says why more
            than one). The relative-entropy phase simulates its closed loop on ``dt``.
        loss: one of :data:`~._losses.LOSSES`; quadrature: one of :data:`~._losses.QUADRATURES`,
            how the ``dt`` part of each step's increment is integrated (:mod:`._losses`).
        ito_correction: subtract from each step's increment a mean-zero estimate of its Itô
            remainder, formed with the network's own Hessian (:mod:`._losses`): less noise in the
            loss, for one to two forward-mode Hessian-vector products per point.
        lr, lr_final: Adam's learning rate, decayed by a cosine to ``lr_final``.
        clip: the gradient-norm clipping threshold.
        exploration: s.d. per control channel of the perturbation added to the learned control
            (a number for every channel); exploration_time: its correlation time (0: white).
        own_paths: with ``F > 1`` heads, each head's loss is taken on the paths that follow its own
            control only (on-policy; the others' paths may lie where the head's task never goes and,
            measured on the paper's Example 2, spoil the heads), and the network is evaluated for that head
            alone on each path (at three heads, a third of its hand-written input gradient); ``False``: every head on every path.
        control_limit: bound per control channel on the learned control in training paths (a number,
            ``nu`` values or a per-member pattern; ``None``: unbounded). Only the training paths
            are bounded, never the controls the trained model gives.
        restarts: the fraction of each batch's paths that start from a state of the previous batch's
            paths (at that state's step), perturbed by ``restart_noise`` (s.d. per state coordinate:
            a number, ``nx`` values or a per-member pattern): the start distribution then follows
            the current policy's own paths, at every time, wherever training takes them.
        renormalise_every: steps between refits of the input normalisation and value scale to the
            latest paths (keeping the function, see :meth:`~.value.ValueNetwork.renormalise`; a
            multiple of ``reuse``; 0: never). The first normalisation comes from paths of an
            untrained network, which may span a region unlike the trained policy's.
        relative_entropy_steps: optimisation steps of the second phase (0: none), each on
            ``relative_entropy_paths`` new closed-loop paths (no exploration, no control limit),
            Adam from ``relative_entropy_lr`` decayed by a cosine to ``lr_final``. On the paper's
            near-deterministic examples the residual loss alone leaves controls that miss the
            targets by metres; this phase corrects them where the closed loop goes (the docs give
            the measurements).
        relative_entropy_dt: the second phase's time step (``None``: ``dt``; ``t_f`` must be a multiple
            of it). Its closed loop runs on Euler steps of this size without substeps, and its cost is
            that of the Euler chain: its minimiser is the optimal control to O(dt). On the damped
            oscillator of ``bench/learned.py``, 400 steps of the phase at ``dt = 0.05`` took the
            control error from 3.5 % to 5.8 %, at ``dt = 0.01`` to 2.7 % (docs/learned_experiment.md).
        relative_entropy_chunk: closed-loop paths simulated and differentiated at a time in the second
            phase (``None``: the whole batch), their gradients summed into the batch's. The phase keeps
            every step's graph until its backward pass, so its memory grows with paths × steps: on the
            damped oscillator of ``bench/learned.py``, 256 paths of 800 steps peaked at 4.8 GB, in
            chunks of 32 at 1.4 GB and 1.7× the time (docs/learned_experiment.md). The paths and
            the gradient are the batch's either way, but for the Itô correction's probes (above
            ``ITO_EXACT_CHANNELS`` noise channels), drawn a chunk at a time. Not with the
            log-variance loss, which centres each step over the whole batch. A run may resume with
            another chunk size.
        checkpoint_every: steps between checkpoints (a multiple of ``reuse``; 0: only at the end).
        seed: the random stream of the rollouts.
    """

    steps: int = 2000
    paths: int = 256
    reuse: int = 1
    dt: float = 0.02
    substeps: int = 1
    loss: str = "path"
    quadrature: str = "trapezoid"
    ito_correction: bool = False
    lr: float = 3e-3
    lr_final: float = 3e-5
    clip: float = 10.0
    exploration: float | tuple[float, ...] = 0.0
    exploration_time: float = 0.0
    control_limit: float | tuple[float, ...] | None = None
    own_paths: bool = True
    restarts: float = 0.0
    restart_noise: float | tuple[float, ...] = 0.0
    renormalise_every: int = 0
    relative_entropy_steps: int = 0
    relative_entropy_paths: int = 128
    relative_entropy_lr: float = 1e-3
    relative_entropy_dt: float | None = None
    relative_entropy_chunk: int | None = None
    checkpoint_every: int = 0
    seed: int = 0

    def __post_init__(self):
        # Numbers as Python ints and floats, whatever they came as (numpy scalars from a sweep): the
        # configuration is part of every checkpoint, and torch's safe loader refuses numpy scalars.
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, numbers.Integral) and not isinstance(value, bool):
                object.__setattr__(self, f.name, int(value))
            elif isinstance(value, numbers.Real) and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
        # Sequences as tuples of floats, whatever they came as (a list, a Hydra ListConfig): the
        # configuration a checkpoint records then compares equal to the same one given again.
        for key in ("exploration", "control_limit", "restart_noise"):
            value = getattr(self, key)
            if value is not None and not isinstance(value, (int, float)):
                object.__setattr__(self, key, tuple(float(v) for v in value))
        for key in ("exploration", "restart_noise"):  # s.d.s: NaN or inf would surface only as a diverged loss
            value = getattr(self, key)
            if not all(math.isfinite(v) and v >= 0 for v in (value if isinstance(value, tuple) else (value,))):
                raise ValueError(f"{key} must be finite and >= 0 on every channel, got {value!r}")
        for key in ("steps", "paths", "reuse", "relative_entropy_paths", "substeps"):
            check_positive_int(key, getattr(self, key))
        if isinstance(self.relative_entropy_steps, bool) or not isinstance(self.relative_entropy_steps, int) or self.relative_entropy_steps < 0:
            raise ValueError(f"relative_entropy_steps must be a non-negative integer, got {self.relative_entropy_steps!r}")
        for key in ("dt", "lr", "lr_final", "clip", "relative_entropy_lr"):
            check_positive_float(key, getattr(self, key))
        if self.relative_entropy_dt is not None:
            object.__setattr__(self, "relative_entropy_dt", check_positive_float("relative_entropy_dt", self.relative_entropy_dt))
        if self.relative_entropy_chunk is not None:
            check_positive_int("relative_entropy_chunk", self.relative_entropy_chunk)
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.relative_entropy_chunk is not None and self.loss == "log_variance":
            raise ValueError("relative_entropy_chunk needs the 'path' or 'one_step' loss: the log-variance loss centres each step "
                             "over the whole batch, so it is not a sum over chunks")
        check_quadrature(self.quadrature)
        if not isinstance(self.ito_correction, bool):
            raise TypeError(f"ito_correction must be True or False, got {self.ito_correction!r}")
        if not 0 <= self.restarts < 1:
            raise ValueError(f"restarts must be in [0, 1), got {self.restarts}")
        if not self.exploration_time >= 0:
            raise ValueError(f"exploration_time must be >= 0, got {self.exploration_time}")
        if self.renormalise_every < 0 or self.renormalise_every % self.reuse:
            raise ValueError(f"renormalise_every must be a non-negative multiple of reuse = {self.reuse}, got {self.renormalise_every}")
        if self.checkpoint_every < 0 or self.checkpoint_every % self.reuse:
            raise ValueError(f"checkpoint_every must be a non-negative multiple of reuse = {self.reuse}, got {self.checkpoint_every}")


def exploration_vector(value, nu: int, like, name: str = "exploration") -> torch.Tensor:
    """``(nu,)`` per-channel values (exploration s.d., control limits, restart noise): a number for every channel, ``nu`` values,
    or one member's pattern repeated over the members of a stacked team (a length dividing ``nu``); ``name`` names the setting."""
    std = as_float(name, value, like.dtype, like.device).reshape(-1)
    if std.numel() == 0 or nu % std.numel():
        raise ValueError(f"{name}: per-channel values must be a number, {nu} values, or a per-member pattern whose length divides {nu}; "
                         f"got {std.tolist()}")
    return std.repeat(nu // std.numel())


class TrainingDiverged(RuntimeError):
    """The loss or its gradient stopped being finite; the last good checkpoint is kept."""


@dataclass
class TrainingHistory:
    """Per optimisation step: the loss, its per-task parts, the learning rate and the gradient norm;
    per step of the second phase its relative-entropy part (each task's mean closed-loop cost over its paths, summed over the tasks, / value scale)."""

    loss: list[float] = field(default_factory=list)
    per_task: list[list[float]] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    grad_norm: list[float] = field(default_factory=list)
    relative_entropy: list[float] = field(default_factory=list)
    seconds: float = 0.0


def step_done(trainer, bar, loss: float, checkpoint_every: int, started: float) -> float:
    """After an optimisation step of ``trainer`` (with ``step``, ``history.seconds`` and ``save()``):
    the progress bar, and every ``checkpoint_every`` steps the training time so far and a checkpoint.
    Returns when the next stretch of training time starts."""
    bar.update()
    bar.set_postfix(loss=f"{loss:.3g}", refresh=False)
    if checkpoint_every and trainer.step % checkpoint_every == 0:
        now = time.perf_counter()
        trainer.history.seconds += now - started
        trainer.save()
        return now
    return started


class ValueTrainer:
    """Trains a :class:`~._value.ValueNetwork` or :class:`~._value.ConditionedValueNetwork`.

    Args:
        network: the learned value (its final cost defines the tasks).
        dynamics, noise, running_cost: the problem the tasks share (``noise.lam`` must be the network's λ).
        starts: where training paths start (:mod:`._sampling`), at times in ``[0, t_f]``.
        config: :class:`TrainingConfig`.
        tasks: for a conditioned network, the distribution of task parameters.
        normalise_from: states ``(*, nx)`` spanning the region the value is wanted on; the inputs
            are normalised from them (the value scale still from a first batch of paths). ``None``:
            from the first batch of uncontrolled paths, which may be much narrower than the region
            the controlled paths reach (a narrow input scale makes ``∇V`` over-sensitive).
        value_scale: the typical size of the value (what the network's output is scaled by). ``None``:
            the RMS of the costs of a first batch of uncontrolled paths, which overstates it where
            the uncontrolled system pays a large final cost that control avoids.
        closed_loop_starts: where the second phase's closed-loop paths start (``None``: ``starts``).
        normalised: ``True`` keeps the network's input normalisation and value scale as they are
            (a trained network trained further, e.g. on states of a team's closed loop); ``False``
            fits them first (``normalise_from``, ``value_scale``).
        checkpoint: a file to write the training state to (and resume from when it exists).
        callback: ``callback(step, record)`` after every step, ``record`` a dict of the step's numbers.
    """

    def __init__(self, network, dynamics, noise, running_cost, starts, config: TrainingConfig, *, tasks=None,
                 normalise_from=None, value_scale: float | None = None, closed_loop_starts=None, normalised: bool = False,
                 checkpoint: str | Path | None = None, callback: Callable[[int, dict], None] | None = None):
        if abs(noise.lam - network.lam) > 1e-12 * network.lam:
            raise ValueError(f"noise.lam = {noise.lam} differs from the network's lam = {network.lam}")
        if dynamics.nx != network.nx or noise.nu != dynamics.nu:
            raise ValueError(f"dimensions differ: network nx = {network.nx}, dynamics (nx, nu) = ({dynamics.nx}, {dynamics.nu}), noise nu = {noise.nu}")
        closed_loop_starts = starts if closed_loop_starts is None else closed_loop_starts
        for name, part in (("starts", starts), ("closed_loop_starts", closed_loop_starts)):
            if part.nx != network.nx:
                raise ValueError(f"{name} give nx = {part.nx} states, the network takes nx = {network.nx}")
        if network.n_params and tasks is None:
            raise ValueError("a conditioned network needs tasks= (a distribution of task parameters)")
        if tasks is not None and tasks.n_params != network.n_params:
            raise ValueError(f"tasks give p = {tasks.n_params} parameters, the network takes {network.n_params}")
        check_compatible(network=network, final_cost=network.final_cost, noise=noise, dynamics=dynamics, running_cost=running_cost,
                         tasks=tasks)
        # A (*B, 1) or summed q would broadcast against the losses' (F, N, B) terms.
        check_running_cost("running_cost", running_cost, network.x_mean.new_ones(2, network.nx))
        if config.ito_correction and not hasattr(network.final_cost, "value_and_grad"):
            # Its gradient would come from autograd, detached: the Hessian products would miss h's part.
            raise ValueError(f"ito_correction needs a final cost with a closed-form value_and_grad (the Hessian products "
                             f"differentiate it in forward mode); {type(network.final_cost).__name__} has none")
        self.n_steps = grid_steps(network.t_final, config.dt, "dt")
        self.closed_loop_dt = config.dt if config.relative_entropy_dt is None else config.relative_entropy_dt
        self.closed_loop_steps = grid_steps(network.t_final, self.closed_loop_dt, "relative_entropy_dt")
        self.network, self.dynamics, self.noise, self.running_cost = network, dynamics, noise, running_cost
        self.starts, self.closed_loop_starts, self.tasks, self.config = starts, closed_loop_starts, tasks, config
        self.exploration = exploration_vector(config.exploration, noise.nu, network)
        self.control_limit = (None if config.control_limit is None else
                              exploration_vector(config.control_limit, noise.nu, network, "control_limit"))
        if self.control_limit is not None and not bool((self.control_limit > 0).all()):
            raise ValueError(f"control_limit must be positive, got {self.control_limit.tolist()}")
        self.restart_noise = exploration_vector(config.restart_noise, network.nx, network, "restart_noise")
        self.correlation = math.exp(-config.dt / config.exploration_time) if config.exploration_time > 0 else 0.0
        if normalise_from is not None:
            check_compatible(network=network, normalise_from=normalise_from)
            if normalise_from.shape[-1] != network.nx:
                raise ValueError(f"normalise_from must be (*, nx) with nx = {network.nx}, got {tuple(normalise_from.shape)}")
            check_finite("normalise_from", normalise_from)
        if normalised and (normalise_from is not None or value_scale is not None):
            raise ValueError("normalised=True keeps the network's normalisation: normalise_from and value_scale would not be used")
        self.normalise_from = normalise_from
        self.value_scale = None if value_scale is None else check_positive_float("value_scale", value_scale)
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.callback = callback
        self.generator = torch.Generator(device=network.device).manual_seed(config.seed)
        self.optimizer = torch.optim.Adam(network.parameters(), lr=config.lr)
        self.schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=config.steps, eta_min=config.lr_final)
        self.history = TrainingHistory()
        self.phase = 1
        self.step = 0
        self.fitted = bool(normalised)
        self.previous: TrainingPaths | None = None

    def draw(self, starts, n: int, dt: float, n_steps: int) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """``n`` start states, start steps on a grid of ``n_steps`` steps of ``dt``, task parameters (or
        ``None``) and the task each path follows."""
        x0, t0 = starts.sample(n, self.generator)
        check_compatible(network=self.network, starts=x0)
        # A start outside [0, t_f] would be clamped to the grid's first or last step: refused instead.
        t_final, slack = self.network.t_final, 1e-9 * max(1.0, self.network.t_final)
        low, high = torch.stack(t0.aminmax()).tolist()  # one sync per batch
        if not (low >= -slack and high <= t_final + slack):
            raise ValueError(f"the start distribution gave start times in [{low:g}, {high:g}], outside [0, t_f] = [0, {t_final:g}]")
        start = torch.round(t0 / dt).long().clamp(0, n_steps - 1)
        params = None if self.tasks is None else self.tasks.sample(n, self.generator)
        return x0, start, params, torch.arange(n, device=x0.device) % self.network.n_tasks

    def sample(self, controlled: bool = True) -> TrainingPaths:
        """A batch of training paths under the current network (``controlled``) or exploration alone."""
        cfg, net = self.config, self.network
        x0, start, params, follows = self.draw(self.starts, cfg.paths, cfg.dt, self.n_steps)
        if controlled and cfg.restarts and self.previous is not None:
            x0, start = self.restart(x0, start)
        return sample_training_paths(
            net, self.dynamics, self.noise, x0, start, dt=cfg.dt, n_steps=self.n_steps, params=params, follows=follows,
            exploration=self.exploration, correlation=self.correlation, generator=self.generator, controlled=controlled,
            control_limit=self.control_limit, substeps=cfg.substeps)

    def closed_loop(self) -> tuple[Tensor, Tensor, Tensor]:
        """One step of the second phase on a new batch of closed-loop paths: the relative entropy plus
        the residual loss on the same (detached) paths, its gradient accumulated into the parameters'
        ``.grad``, ``relative_entropy_chunk`` paths at a time (a non-finite chunk adds none). Returns
        ``(loss, residual part, its per-task parts)``, detached; the relative-entropy part is appended
        to the history."""
        cfg, net = self.config, self.network
        n, n_steps = cfg.relative_entropy_paths, self.closed_loop_steps
        x0, start, params, follows = self.draw(self.closed_loop_starts, n, self.closed_loop_dt, n_steps)
        # The batch's noise in one draw: chunked or not, the paths are the same.
        z = torch.randn((n_steps, n, self.noise.nu), generator=self.generator, dtype=x0.dtype, device=x0.device)
        chunk = n if cfg.relative_entropy_chunk is None else cfg.relative_entropy_chunk
        paths_per_task = steps_per_task = None
        if chunk < n:  # each chunk's sums divided by the whole batch's counts: the chunks' losses add up to the batch's
            paths_per_task = own_paths(follows, net.n_tasks).sum(1).clamp_min(1).to(x0.dtype)
            active = torch.arange(n_steps, device=start.device).unsqueeze(1) >= start.unsqueeze(0)  # TrainingPaths.active
            counted = self.residual_steps(active, follows).to(x0.dtype).expand(net.n_tasks, n_steps, n)
            steps_per_task = counted.sum((1, 2)).clamp_min(1)
        entropy = residual = per_task = 0.0
        for first in range(0, n, chunk):
            part = slice(first, first + chunk)
            cost, paths = closed_loop_costs(net, self.dynamics, self.noise, self.running_cost, x0[part], start[part], dt=self.closed_loop_dt,
                                            n_steps=n_steps, params=None if params is None else params[part], follows=follows[part],
                                            generator=self.generator, z=z[:, part])
            part_entropy, _ = relative_entropy_loss(cost, follows[part], net.n_tasks, net.value_scale, paths_per_task)
            part_residual, part_per_task = self.loss(paths, steps_per_task)
            loss = part_entropy + part_residual
            if torch.isfinite(loss):
                loss.backward()
            entropy, residual, per_task = entropy + part_entropy.detach(), residual + part_residual.detach(), per_task + part_per_task
        self.history.relative_entropy.append(float(entropy))
        return entropy + residual, residual, per_task

    def start_phase_two(self) -> None:
        """A fresh Adam and cosine schedule for the relative-entropy phase."""
        cfg = self.config
        self.optimizer = torch.optim.Adam(self.network.parameters(), lr=cfg.relative_entropy_lr)
        self.schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=cfg.relative_entropy_steps, eta_min=cfg.lr_final)
        self.phase = 2

    def restart(self, x0, start):
        """Replace a ``restarts`` fraction of the starts by perturbed states of the previous batch."""
        prev, n = self.previous, x0.shape[0]
        g, device = self.generator, x0.device
        chosen = torch.rand(n, generator=g, device=device) < self.config.restarts
        path = torch.randint(0, n, (n,), generator=g, device=device)
        # A step uniform over the chosen path's active steps (its start .. N-1).
        first = prev.start[path]
        step = first + (torch.rand(n, generator=g, device=device) * (self.n_steps - first)).long()
        perturbed = prev.states[step, path] + torch.randn(x0.shape, generator=g, dtype=x0.dtype, device=device) * self.restart_noise
        return torch.where(chosen.unsqueeze(-1), perturbed, x0), torch.where(chosen, step, start)

    def fit_normalisation(self) -> None:
        """Normalise the network's inputs and value scale from a first batch of uncontrolled paths."""
        paths = self.sample(controlled=False)
        with torch.no_grad():
            _, increments, final = step_terms(self.network, self.dynamics, self.noise, self.running_cost, paths, self.config.quadrature)
            # Cost to go from each path's start (of an uncontrolled path: a scale, not the value).
            rows = torch.arange(paths.start.shape[0], device=paths.start.device)
            start_states = paths.states[paths.start, rows]
            cost_to_go = final + increments.sum(1)
            final_at_start = self.network.final_value(start_states, paths.params)
        active = torch.cat((paths.active, paths.active[-1:]), 0)
        states = paths.states[active] if self.normalise_from is None else self.normalise_from
        self.network.fit_normalisation(states, cost_to_go, final_at_start, paths.params)
        if self.value_scale is not None:
            self.network.value_scale.fill_(self.value_scale)
        self.fitted = True

    def renormalise(self, paths: TrainingPaths) -> None:
        """Refit the network's normalisation to ``paths`` (states and cost-to-go scale), keeping its function."""
        with torch.no_grad():
            _, increments, final = step_terms(self.network, self.dynamics, self.noise, self.running_cost, paths, self.config.quadrature)
            to_go = final.unsqueeze(1) + increments.flip(1).cumsum(1).flip(1)  # (F, N, B)
            if self.network.final_blend is None:
                to_go = to_go - self.network.final_value(paths.states[:-1], None if paths.params is None else paths.params.unsqueeze(0))
            spread = to_go[:, paths.active].pow(2).mean().sqrt()
        active = torch.cat((paths.active, paths.active[-1:]), 0)
        scale = spread if self.value_scale is None and bool(torch.isfinite(spread)) and spread > 1e-8 else None
        for param in self.network.renormalise(paths.states[active], scale):
            self.optimizer.state.pop(param, None)

    def loss(self, paths: TrainingPaths, count: Tensor | None = None):
        """The residual loss on ``paths`` and its per-task parts (``count``: see :func:`~._losses.path_loss`)."""
        value, increments, final = step_terms(self.network, self.dynamics, self.noise, self.running_cost, paths, self.config.quadrature,
                                              self.config.ito_correction, self.generator, own_only=self.config.own_paths)
        return path_loss(self.config.loss, value, increments, final, self.residual_steps(paths.active, paths.follows),
                         self.network.value_scale, count)

    def residual_steps(self, active: Tensor, follows: Tensor) -> Tensor:
        """The steps ``(N, B)`` the residual loss is taken on, or ``(F, N, B)``: each task's on its own paths (``own_paths``)."""
        if self.config.own_paths and self.network.n_tasks > 1:
            return active.unsqueeze(0) & own_paths(follows, self.network.n_tasks).unsqueeze(1)
        return active

    def state(self) -> dict:
        return {
            "step": self.step, "phase": self.phase, "optimizer": self.optimizer.state_dict(), "schedule": self.schedule.state_dict(),
            "generator": self.generator.get_state(), "history": asdict(self.history), "config": asdict(self.config),
            # The restarts of the next batch come from the last one: part of the state, for exact resumption.
            "previous": None if self.previous is None else {"states": self.previous.states, "start": self.previous.start},
            "distributions": self.distributions(),
        }

    def distributions(self) -> dict:
        """What the training paths' starts and tasks are drawn from (:func:`~._sampling.describe`)."""
        return {name: describe(part) for name, part in (("starts", self.starts), ("closed_loop_starts", self.closed_loop_starts),
                                                        ("tasks", self.tasks))}

    def save(self) -> None:
        if self.checkpoint is not None:
            save_checkpoint(self.checkpoint, self.network, dynamics=self.dynamics, noise=self.noise,
                            running_cost=self.running_cost, training=self.state())

    def _check_same_distributions(self, saved: dict | None) -> None:
        """Refuse a resume whose starts or tasks are drawn from another distribution than the saved
        run's (it would train on a mixture of both, silently). A checkpoint from before they were
        recorded, or a distribution that does not describe itself, is not compared."""
        if saved is None:
            return
        for name, ours in self.distributions().items():
            theirs = saved.get(name)
            if ours is None or theirs is None:
                continue
            where = description_difference(theirs, ours)
            if where is not None:
                raise ValueError(f"{self.checkpoint} was trained with other {name} ({where} differs): resume with the same "
                                 "ones or start a new checkpoint")

    def resume(self) -> bool:
        """Load the training state from the checkpoint if there is one; ``False`` when starting fresh.

        Everything is checked before the network is touched: the configuration, the network's kind,
        architecture and dtype (a checkpoint from before an architecture setting existed was built
        as its default: see :func:`~._checkpoint.saved_architecture`) and the problem's fingerprint.
        A refused checkpoint leaves the network as it was.
        """
        if self.checkpoint is None or not self.checkpoint.exists():
            return False
        payload = read_checkpoint(self.checkpoint)
        training = payload.get("training")
        if training is None:
            raise ValueError(f"{self.checkpoint} holds a network without training state: it cannot be resumed")
        # Checkpoints from before a setting existed were trained as its old behaviour.
        saved = {"substeps": 1, "quadrature": "left", "ito_correction": False, "relative_entropy_dt": None} | {
            k: (tuple(v) if isinstance(v, list) else v) for k, v in training["config"].items()}
        # The chunk size sets the second phase's memory, not what it trains.
        saved.pop("relative_entropy_chunk", None)
        ours = asdict(self.config)
        ours.pop("relative_entropy_chunk")
        check_same_config(self.checkpoint, saved, ours)
        self._check_same_distributions(training.get("distributions"))
        differs = resume_mismatch(payload, self.network, self.dynamics, self.noise, self.running_cost)
        if differs is not None:
            raise ValueError(f"{self.checkpoint} {differs}")
        self.network.load_state_dict(payload["state_dict"])
        if int(training.get("phase", 1)) == 2:
            self.start_phase_two()
        self.optimizer.load_state_dict(training["optimizer"])
        self.schedule.load_state_dict(training["schedule"])
        self.generator.set_state(training["generator"])
        self.history = TrainingHistory(**training["history"])
        self.step = int(training["step"])
        if training.get("previous") is not None:
            prev = training["previous"]
            states = prev["states"].to(self.network.device)
            self.previous = TrainingPaths(states, states[1:, :, :self.noise.nu], states[1:, :, :self.noise.nu], states[:, 0, 0],
                                          prev["start"].to(self.network.device), None, prev["start"])
        self.fitted = True
        return True

    def train(self, progress: bool = False) -> TrainingHistory:
        """Run (or resume) training to ``config.steps + config.relative_entropy_steps``; returns the history.

        Raises:
            TrainingDiverged: when the loss or its gradient is not finite (the checkpoint keeps
                the last good state).
        """
        cfg = self.config
        self.resume()
        if not self.fitted:
            self.fit_normalisation()
        started = time.perf_counter()
        paths = None
        total = cfg.steps + cfg.relative_entropy_steps
        bar = tqdm(total=total, initial=self.step, desc="training", disable=not progress, file=sys.stderr)
        while self.step < total:
            if self.phase == 1 and self.step >= cfg.steps:
                self.start_phase_two()
            self.optimizer.zero_grad(set_to_none=True)
            if self.phase == 2:
                loss, residual, per_task = self.closed_loop()  # its gradient accumulated chunk by chunk
            else:
                if paths is None or self.step % cfg.reuse == 0:
                    paths = self.previous = self.sample()
                    if cfg.renormalise_every and self.step and self.step % cfg.renormalise_every == 0:
                        self.renormalise(paths)
                loss, per_task = self.loss(paths)
                residual = loss.detach()
                if torch.isfinite(loss):
                    loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.network.parameters(), cfg.clip)
            if not (torch.isfinite(loss) and torch.isfinite(grad_norm)):
                bad = [f + 1 for f in (~torch.isfinite(per_task)).nonzero().flatten().tolist()]
                kept = f"; the checkpoint {self.checkpoint} keeps the last good state" if self.checkpoint else ""
                raise TrainingDiverged(
                    f"the {cfg.loss if self.phase == 1 else 'relative-entropy'} loss became non-finite at step {self.step + 1} (loss {loss.item()}, gradient norm "
                    f"{grad_norm.item()}, tasks {bad or 'all finite: the gradient'}){kept}; lower lr or clip")
            self.optimizer.step()
            self.schedule.step()
            self.step += 1
            # The residual loss in both phases (the second also minimises the relative entropy, recorded apart).
            record = {"loss": residual.item(), "per_task": per_task.tolist(), "lr": self.schedule.get_last_lr()[0],
                      "grad_norm": grad_norm.item()}
            if self.phase == 2:
                record["relative_entropy"] = self.history.relative_entropy[-1]
            for key in ("loss", "per_task", "lr", "grad_norm"):
                getattr(self.history, key).append(record[key])
            if self.callback is not None:
                self.callback(self.step, record)
            started = step_done(self, bar, record["loss"], cfg.checkpoint_every, started)
        bar.close()
        self.history.seconds += time.perf_counter() - started
        self.save()
        return self.history
