"""Bench: learned values against closed forms, and a learned control step against a path-integral update.

One JSON line. Closed forms (docs/math.md §2), each trained from scratch on the path loss with the
trapezoid quadrature (paths on substeps of 0.005 where there is drift: docs/math.md §1):
(a) Brownian motion ``dx = σ dw`` in ``n = 1, 10, 100`` dimensions with ``h = (α/2)‖x‖²``
    (σ = λ = α = 1, T = 1; at n = 100 three hidden layers, elsewhere two), training paths from ``x0 ~ N(0, I)``, half at ``t = 0`` and half at a time
    uniform in ``[0, 0.9 T]`` (the same for (b) and (c)), evaluation paths from ``x0 ~ N(0, I)`` at ``t = 0``;
(b) a linear-quadratic problem with drift and noise in the velocity only (a damped oscillator,
    ``A = [[0, 1], [−1, −0.5]]``, ``B = (0, 1)ᵀ``, ``Q = I``, ``Q_f = 5I``, σ = λ = 1, T = 2): the Riccati
    solution (RK4 on a fine grid) is the oracle; the network in the blended form ``final_blend = 0.05 T``,
    trained 3000 steps at dt = 0.025 (the others at 0.05: with drift, the path loss's noise floor at 0.05
    is as large as the error left), then 400 steps of the relative-entropy phase on dt = 0.01 from the
    evaluation's starts;
(c) the two-task mixture ``log Z = logsumexp_f(log w_f + log Z^f)`` of Brownian heads in 2-D with
    goals ±(1, 0.5): Theorem 2 on the learned heads against the closed-form composite.
Every problem is trained with the Itô correction of the loss (``TrainingConfig.ito_correction``).
For each: the relative L2 error of the learned control along the learned policy's own paths, the
RMS error of ``V`` over the RMS of ``V`` on those paths, the closed-loop cost against the optimal
policy's under the same noise (ratio of means, paired bootstrap 95 % CI), and the training time.
(d) speed: one learned control step for all ``F`` tasks and the Theorem 2 composite for 20 episodes
    against one path-integral update at train/continuous.py's default controller (K = 64, the
    whole 100-step window), both on subsystem {1, 2, 3} of the paper's Example 2; median times of
    interleaved measurements (20 learned steps, then one update, 30 times).
The process keeps freed memory for reuse (``torch_lsoc.keep_freed_memory``), as the training entry points do.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch

from torch_lsoc import AgentGraph, keep_freed_memory
from torch_lsoc.continuous import (
    ComposedPolicy,
    ControlNoise,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticCost,
    QuadraticFinalCost,
    RecedingHorizonController,
    TeamDynamics,
)
from torch_lsoc.continuous.learned import (
    GaussianStarts,
    LearnedDesirability,
    MixedStarts,
    TrainingConfig,
    ValueNetwork,
    ValueTrainer,
    actuated_coordinates,
    composite_log_z,
)
from torch_lsoc.models import Unicycle, UnicycleTeam

F32 = torch.float32
# Riccati: path-loss steps at dt = 0.025, then relative-entropy steps at dt = 0.01 (docs/learned_experiment.md).
RICCATI_STEPS, RE_STEPS, RE_LR = 3000, 400, 3e-4
# A learned quadratic form beside the MLP on the problems whose targets the MLP alone missed, n = 100 and Riccati
# (ValueNetwork's quadratic_degree; docs/learned_experiment.md): their values are quadratic in the state.
QUADRATIC_DEGREE = 4
SECTIONS = ("brownian_n1", "brownian_n10", "brownian_n100", "lq_riccati", "mixture_2d", "speed")


class Brownian:
    """``dx = σ dw``, ``h^f = (α/2)‖x − g_f‖²``: ``V^f = λ[(n/2) log(1 + ασ²τ/λ) + α‖x − g_f‖²/(2(λ + ασ²τ))]``."""

    def __init__(self, n: int, goals=None, sigma=1.0, lam=1.0, alpha=1.0, t_final=1.0, quadratic_degree=None):
        self.n, self.sigma, self.lam, self.alpha, self.t_final = n, sigma, lam, alpha, t_final
        self.quadratic_degree = quadratic_degree
        self.goals = torch.zeros(1, n) if goals is None else torch.as_tensor(goals, dtype=torch.float64)
        self.dynamics = LinearSDE.brownian(n, dtype=F32)
        self.noise = ControlNoise(torch.full((n,), sigma, dtype=F32), lam)
        self.final_cost = QuadraticFinalCost(self.goals.to(F32), alpha)
        self.running_cost = None
        self.substeps = 1  # without drift the Euler chain under a step's constant control is exact
        self.final_blend = None  # the additive form: the network's share vanishes with τ, and so does its error
        self.relative_entropy = {}  # no second phase

    def value(self, x, t):  # (F, *B), float64
        s = self.lam + self.alpha * self.sigma**2 * (self.t_final - t)
        d = x.unsqueeze(0) - self.goals.reshape(-1, *(1,) * (x.ndim - 1), self.n)
        return self.lam * (0.5 * self.n * math.log(s / self.lam) + self.alpha * d.pow(2).sum(-1) / (2 * s))

    def control(self, x, t):  # (F, *B, n)
        s = self.lam + self.alpha * self.sigma**2 * (self.t_final - t)
        return -(self.sigma**2) * self.alpha * (x.unsqueeze(0) - self.goals.reshape(-1, *(1,) * (x.ndim - 1), self.n)) / s

    def step(self, x, u, dt, z):
        return x + u * dt + self.sigma * math.sqrt(dt) * z


class Riccati:
    """``dx = Ax dt + B(u dt + σ dw)``, ``q = ½xᵀQx``, ``h = ½xᵀQ_f x``: ``V = ½xᵀP(t)x + c(t)`` by RK4."""

    def __init__(self, t_final=2.0, grid=20_000):
        d = torch.float64
        self.A = torch.tensor([[0.0, 1.0], [-1.0, -0.5]], dtype=d)
        self.B = torch.tensor([[0.0], [1.0]], dtype=d)
        self.sigma, self.lam, self.t_final, self.n = 1.0, 1.0, t_final, 2
        self.Q, self.Qf = torch.eye(2, dtype=d), 5 * torch.eye(2, dtype=d)
        self.dynamics = LinearSDE(self.A.to(F32), self.B.to(F32))
        self.noise = ControlNoise(torch.tensor([self.sigma], dtype=F32), self.lam)
        self.final_cost = QuadraticFinalCost(torch.zeros(1, 2, dtype=F32), matrix=self.Qf.to(F32))
        self.running_cost = QuadraticCost(self.Q.to(F32))
        self.substeps = 5  # of the training dt = 0.025: an Euler chain with drift is biased by O(dt) (docs/math.md §1)
        # V = e^{−τ/τ_b} h + (1 − e^{−τ/τ_b}) s N: the final cost's slope in the velocity (5v) is about 5× the
        # value's away from t_f, which the additive form h + (τ/t_f) s N would have to cancel. τ_b = 0.05 t_f is about
        # the time P_vv takes to fall from Q_f's 5 (to 3.1 at τ = 0.1, 2.3 at 0.2): then N's own P_vv,
        # (P − e^{−τ/τ_b} Q_f)/(1 − e^{−τ/τ_b}), rises smoothly from 1.45 to 2.1 over the last quarter; with 0.1 t_f
        # it falls from 1.2 to −0.6 (docs/learned_experiment.md).
        self.final_blend = 0.05 * t_final
        self.quadratic_degree = QUADRATIC_DEGREE
        # A second phase on the closed loop's own cost from the evaluation's starts, on dt = 0.01: the path
        # loss's noise floor at dt = 0.05 hides what is left of its error (docs/learned_experiment.md).
        self.relative_entropy = {"relative_entropy_steps": RE_STEPS, "relative_entropy_paths": 256, "relative_entropy_lr": RE_LR,
                                 "relative_entropy_dt": 0.01}
        R_inv = torch.eye(1, dtype=d) * self.sigma**2 / self.lam
        S, noise = self.B @ R_inv @ self.B.T, self.sigma**2 * self.B @ self.B.T
        f = lambda P: self.A.T @ P + P @ self.A - P @ S @ P + self.Q  # noqa: E731  −Ṗ
        h = t_final / grid
        P, c = self.Qf.clone(), 0.0
        Ps, cs = [P], [c]
        for _ in range(grid):  # backwards in time from P(T) = Q_f
            k1 = f(P)
            k2 = f(P + h / 2 * k1)
            k3 = f(P + h / 2 * k2)
            k4 = f(P + h * k3)
            P_next = P + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            c += h * 0.25 * (torch.trace(noise @ P) + torch.trace(noise @ P_next)).item()  # −ċ = ½ tr(BσσᵀBᵀP)
            P = P_next
            Ps.append(P)
            cs.append(c)
        self.P, self.c, self.grid = torch.stack(Ps[::-1]), torch.tensor(cs[::-1], dtype=d), grid

    def _at(self, t):
        i = min(self.grid, max(0, round(t / self.t_final * self.grid)))
        return self.P[i], self.c[i]

    def value(self, x, t):
        P, c = self._at(t)
        return (0.5 * ((x @ P) * x).sum(-1) + c).unsqueeze(0)

    def control(self, x, t):
        P, _ = self._at(t)
        return (-(x @ P @ self.B) * self.sigma**2 / self.lam).unsqueeze(0)

    def step(self, x, u, dt, z):
        return x + (x @ self.A.T + u @ self.B.T) * dt + self.sigma * math.sqrt(dt) * z @ self.B.T


def train(problem, steps: int, width: int, paths: int, dt: float, seed: int = 0, depth: int = 2, quick: bool = False):
    torch.manual_seed(seed)
    network = ValueNetwork(problem.final_cost, lam=problem.lam, t_final=problem.t_final, width=width, depth=depth, dtype=F32,
                           final_blend=problem.final_blend, quadratic_degree=problem.quadratic_degree)
    # Half the paths start at t = 0, half at a time uniform in [0, 0.9 t_f]. From uniform start times alone,
    # the paths active at time t are a fraction t/(0.9 t_f) of the batch: the early times, where the
    # network's share of V is largest, would see the fewest (docs/learned_experiment.md gives the errors).
    starts = MixedStarts([GaussianStarts(torch.zeros(problem.n), torch.ones(problem.n), latest=latest * problem.t_final, dtype=F32)
                          for latest in (0.9, 0.0)])
    # Fresh paths at every step (reuse 1, TrainingConfig's default): the errors fall with the paths the loss sees.
    # The Itô correction lowered every problem's errors, at up to 2.8× the training time (docs/learned_experiment.md).
    second = dict(problem.relative_entropy)
    if quick and second:
        second.update(relative_entropy_steps=2, relative_entropy_paths=16)
    config = TrainingConfig(steps=steps, paths=paths, dt=dt, substeps=problem.substeps, quadrature="trapezoid", lr=3e-3, lr_final=1e-5, clip=100.0, seed=seed,
                            ito_correction=True, **second)
    # The second phase's paths start where the evaluation's do: x0 ~ N(0, I) at t = 0.
    evaluation_starts = GaussianStarts(torch.zeros(problem.n), torch.ones(problem.n), latest=0.0, dtype=F32)
    trainer = ValueTrainer(network, problem.dynamics, problem.noise, problem.running_cost, starts, config, closed_loop_starts=evaluation_starts)
    start = time.perf_counter()
    history = trainer.train()
    return network, time.perf_counter() - start, history


def evaluate(problem, policy_control, episodes: int = 2000, dt: float = 0.01, seed: int = 5, log_weights=None) -> dict:
    """Errors of ``policy_control(x, t) -> (u (B, nu), V (B,))`` along its own paths, and its cost
    against the optimal policy's under the same noise. With ``log_weights``, the oracle is the
    composite of ``problem``'s tasks."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(episodes, problem.n, generator=g, dtype=torch.float64)
    x_opt = x.clone()
    cost, cost_opt = torch.zeros(episodes, dtype=torch.float64), torch.zeros(episodes, dtype=torch.float64)
    num = den = v_num = v_den = 0.0
    R = problem.lam / problem.sigma**2
    q = (lambda y: 0.5 * ((y @ problem.Q) * y).sum(-1)) if isinstance(problem, Riccati) else (lambda y: 0.0 * y[..., 0])

    def oracle(y, t):
        v, u = problem.value(y, t), problem.control(y, t)
        if log_weights is None:
            return u[0], v[0]
        w = torch.softmax(log_weights.reshape(-1, 1) - v / problem.lam, 0)  # W_f = softmax(log w̃_f + log Z^f)
        return (w.unsqueeze(-1) * u).sum(0), -problem.lam * torch.logsumexp(log_weights.reshape(-1, 1) - v / problem.lam, 0)

    for k in range(round(problem.t_final / dt)):
        t = k * dt
        u, v = policy_control(x.float(), t)
        u, v = u.double(), v.double()
        u_star, v_star = oracle(x, t)
        num, den = num + (u - u_star).pow(2).sum().item(), den + u_star.pow(2).sum().item()
        v_num, v_den = v_num + (v - v_star).pow(2).sum().item(), v_den + v_star.pow(2).sum().item()
        u_opt = oracle(x_opt, t)[0]
        cost += (q(x) + 0.5 * R * u.pow(2).sum(-1)) * dt
        cost_opt += (q(x_opt) + 0.5 * R * u_opt.pow(2).sum(-1)) * dt
        z = torch.randn(x.shape[0], problem.noise.nu, generator=g, dtype=torch.float64)
        x, x_opt = problem.step(x, u, dt, z), problem.step(x_opt, u_opt, dt, z)
    final = lambda y: -problem.lam * torch.logsumexp(  # noqa: E731  the (composite) final cost
        (torch.zeros(1, dtype=torch.float64) if log_weights is None else log_weights).reshape(-1, 1)
        - problem.value(y, problem.t_final) / problem.lam, 0)
    cost, cost_opt = cost + final(x), cost_opt + final(x_opt)
    ratios = []
    for b in range(200):
        i = torch.randint(0, episodes, (episodes,), generator=torch.Generator().manual_seed(b))
        ratios.append((cost[i].mean() / cost_opt[i].mean()).item())
    ratios.sort()
    return {"control_rel_l2": math.sqrt(num / den), "value_rel_rms": math.sqrt(v_num / v_den),
            "cost_ratio": (cost.mean() / cost_opt.mean()).item(), "cost_ratio_ci95": [ratios[4], ratios[-5]]}


def final_loss(history) -> float:
    """The residual loss, the mean of the last 20 steps."""
    return sum(history.loss[-20:]) / 20


def closed_form(name: str, problem, steps: int, width: int, paths: int, dt: float, depth: int = 2, quick: bool = False, seed: int = 0) -> dict:
    print(f"{name}: training {steps} steps", file=sys.stderr, flush=True)  # stdout is the JSON line alone
    network, seconds, history = train(problem, steps, width, paths, dt, seed=seed, depth=depth, quick=quick)
    model = LearnedDesirability(network, problem.dynamics, problem.noise)

    def control(x, t):
        e = model.estimate(x, t)
        return e.control[0], -problem.lam * e.log_z[0]

    second = {"relative_entropy_steps": len(history.relative_entropy)} if history.relative_entropy else {}
    return {name: {**evaluate(problem, control), "train_s": seconds, "steps": steps, **second, "depth": depth,
                   "quadratic_degree": problem.quadratic_degree, "final_loss": final_loss(history)}}


def mixture(steps: int, width: int, paths: int, dt: float, seed: int = 0) -> dict:
    problem = Brownian(2, goals=[[1.0, 0.5], [-1.0, -0.5]])
    print(f"mixture_2d: training {steps} steps", file=sys.stderr, flush=True)
    network, seconds, history = train(problem, steps, width, paths, dt, seed=seed)
    log_w = torch.log(torch.tensor([0.5, 0.5]))
    policy = ComposedPolicy(LearnedDesirability(network, problem.dynamics, problem.noise), log_w)
    composite = composite_log_z(network, log_w)

    def control(x, t):
        return policy.act(x, t).control, -problem.lam * composite(x, t)[0].detach()

    return {"mixture_2d": {**evaluate(problem, control, log_weights=log_w.double()), "train_s": seconds, "steps": steps,
                           "final_loss": final_loss(history)}}


def speed(repeats: int) -> dict:
    """One learned step (F = 2 heads and their composite, 20 episodes; the experiment's network: width 64, the actuated split)
    vs one path-integral update (K = 64, T = 100)."""
    d = torch.float32
    team = TeamDynamics.replicate(Unicycle(), 3)
    noise = ControlNoise(torch.tensor([0.05, 0.025] * 3, dtype=d), 0.0125)
    starts = torch.tensor([[10, 10, 0.3, 0], [10, 30, 0.3, 0], [10, 20, 0.3, 0]], dtype=d)
    paper = UnicycleTeam.build(AgentGraph(3, [(1, 2), (2, 3)]), starts, [35.0, 20.0], [[35.0, 28.0], [35.0, 14.0]], pairs=[(1, 2)],
                               offsets=False)  # subsystem 2 = {1, 2, 3}: Example 2's q_2 and final costs
    q, h = paper.running[2], paper.final[2]
    x = starts.reshape(12).expand(20, 12).clone()
    network = ValueNetwork(h, lam=0.0125, t_final=20.0, width=64, dtype=d, actuated=actuated_coordinates(team, x[:1]), actuated_scale=0.01)  # the experiment's network
    learned = ComposedPolicy(LearnedDesirability(network, team, noise), torch.log(torch.tensor([0.5, 0.5])))
    sampled = RecedingHorizonController(PathIntegralEstimator(team, noise, h, horizon=100, dt=0.2, n_rollouts=64, running_cost=q,
                                                              generator=torch.Generator().manual_seed(0)), log_weights=torch.log(torch.tensor([0.5, 0.5])))

    def seconds(fn, calls):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        return (time.perf_counter() - start) / calls

    learned_step, update = (lambda: learned.act(x, 0.0)), (lambda: (sampled.reset(), sampled.act(x, 0.0)))
    learned_step(), update()  # warm-up
    # Interleaved, so that a slow spell of the shared machine falls on both sides alike.
    pairs = [(seconds(learned_step, 20), seconds(update, 1)) for _ in range(repeats)]
    learned_s, sampled_s = (statistics.median(side) for side in zip(*pairs, strict=True))
    return {"speed": {"learned_step_s": learned_s, "path_integral_update_s": sampled_s, "ratio": sampled_s / learned_s,
                      "episodes": 20, "K": 64, "horizon": 100}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny schedules, no accuracy claims")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=SECTIONS, help="run these sections alone")
    parser.add_argument("--seed", type=int, default=0, help="the training runs' seed (the evaluation's paths stay the same)")
    args = parser.parse_args()
    keep_freed_memory()  # a training step's temporaries reused, not faulted in again: a sixth of its time (torch_lsoc._allocator)
    q, seed = args.quick, args.seed
    out = {"machine": {"threads": torch.get_num_threads(), "load_1min": os.getloadavg()[0], "quick": q, "seed": seed}}
    sections = {
        "brownian_n1": lambda: closed_form("brownian_n1", Brownian(1), 20 if q else 1000, 32 if q else 128, 32 if q else 256, 0.05, seed=seed),
        "brownian_n10": lambda: closed_form("brownian_n10", Brownian(10), 20 if q else 3000, 32 if q else 128, 32 if q else 256, 0.05, seed=seed),
        # Three hidden layers at n = 100: two of 256 units fit V − h (a quadratic form in 100 inputs times a
        # function of time) to 6.4 % in the control even by regression on the closed form (docs/learned_experiment.md).
        "brownian_n100": lambda: closed_form("brownian_n100", Brownian(100, quadratic_degree=QUADRATIC_DEGREE), 10 if q else 3000,
                                             32 if q else 256, 32 if q else 256, 0.05, depth=3, seed=seed),
        "lq_riccati": lambda: closed_form("lq_riccati", Riccati(), 20 if q else RICCATI_STEPS, 32 if q else 128, 32 if q else 256, 0.025,
                                          quick=q, seed=seed),
        "mixture_2d": lambda: mixture(20 if q else 2000, 32 if q else 128, 32 if q else 256, 0.05, seed=seed),
        "speed": lambda: speed(3 if q else 30),
    }
    for name in SECTIONS:
        if name in args.only:
            out.update(sections[name]())
    out["machine"]["load_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
