"""Bench: torch_lsoc's continuous path-integral control vs pytorch-mppi, side by side, one JSON line.

Workload: the control update of subsystem {1, 2, 3} of the paper's Example 2 (docs/continuous_experiment.md): three
unicycles stacked into a 12-dimensional joint state with a 6-dimensional control, the paper's
running cost of agent 2 and the paper's final cost, same K, horizon, dt, λ and model noise on both
sides. pytorch-mppi (pip ``pytorch-mppi``) gets the same Euler–Maruyama dynamics
``x + (f(x) + B v) dt``, the running cost ``q(x) dt`` and the final cost ``h(x_T)``, control noise
covariance ``σσᵀ/dt`` (so its perturbation cost ``λ uᵀΣ⁻¹ε`` is our Girsanov term ``ûᵀRσΔw``)
and a zero initial plan. The running cost's constant offsets (the paper's ``d_max``) are left out:
they shift every rollout's cost by the same amount and change neither controller, and without them
the closed-loop cost is positive, so its ratio means something.

(a) F = 1: median time per control update, ratio theirs/ours.
(b) F = 8 final costs (8 targets): theirs needs 8 controllers, or MPPI_Batched with the final cost
    folded into the last step's running cost; ours shares one batch of rollouts. Ratio against the
    faster of the two. The batched one evaluates all 8 × 8 task/environment final costs and keeps
    the 8 it needs (about 0.27 ms of its 8.7 ms measured): the ratio overstates ours by 3–6 %.
Running costs: pytorch-mppi charges ``q`` of the state after each step, the library of the state
before it (the left-point rule its closed-loop cost is scored with), so the two plans differ (the
first control by 14 % on the same rollouts) while the closed-loop cost ratio moved by 0.2 % at most.
``_compiled``: (a) and (b) with ``PathIntegralEstimator(compile=True)``, timed in the same rounds
    (after their first call, which compiles: ``compile_first_call_s``; the F = 8 one, compiled second,
    reuses what torch's compile cache kept of the first).
``consecutive_calls``: (a) and (b) again with 5 updates of each side in a row per round, as a
    control loop calls them (warm caches); in (a) and (b) every call follows the other side's.
(a'), (b') the same two update timings at train/continuous.py's default controller (K = 64, the
    whole 100-step window, dt = 0.2, λ = 0.0125, σ = (0.05, 0.025), final-cost scale 80):
    ``experiment_defaults``. Few rollouts over long windows: per-step overhead weighs more here.
    This times the first step's full window; the experiment's later windows shrink towards t_f.
(c) closed-loop cost of the shared task (new target (35, 20)) over seeds, same plant disturbance
    per seed on both sides: ratio mean(ours)/mean(theirs) with a paired bootstrap 95% CI.
(d) ``linear_2_state``: a 2-state linear system (damped double integrator, one control, quadratic
    costs, K = 500, horizon 15), where per-step overhead is all there is: update times and the
    closed-loop cost ratio as in (c).
``--keep-freed-memory``: the process keeps freed memory for reuse (``torch_lsoc.keep_freed_memory``, as
train/continuous.py does), both sides alike; it speeds up ``MPPI_Batched`` more than the library's update.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from functools import partial

import torch
from pytorch_mppi import MPPI, MPPI_Batched

from torch_lsoc import AgentGraph, keep_freed_memory
from torch_lsoc.continuous import (
    ControlNoise,
    DistanceFinalCost,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticCost,
    QuadraticFinalCost,
    RecedingHorizonController,
    TeamDynamics,
    euler_maruyama_step,
    path_cost,
)
from torch_lsoc.models import Unicycle, UnicycleTeam

F64 = torch.float64
START = torch.tensor([10, 10, 0.3, 0, 10, 30, 0.3, 0, 10, 20, 0.3, 0], dtype=F64)
NEW_TARGET = (35.0, 20.0)
DISTURBANCE = (0.05, 0.025)


class Workload:
    def __init__(self, n_rollouts: int, horizon: int, dt: float, lam: float, sigma=(1.0, 0.5), scale=10.0):
        self.K, self.T, self.dt, self.lam, self.sigma = n_rollouts, horizon, dt, lam, list(sigma)
        self.team = TeamDynamics.replicate(Unicycle(), 3)
        self.noise = ControlNoise(torch.tensor(sigma * 3, dtype=F64), lam)
        ys = torch.linspace(14.0, 28.0, 8, dtype=F64)
        self.targets8 = torch.stack([torch.tensor([35.0, 0.0], dtype=F64) + torch.tensor([0.0, 1.0], dtype=F64) * y for y in ys])
        # Subsystem 2 = {1, 2, 3} of the paper's chain: q_2 with the goal term at the new target for every task.
        self.paper = UnicycleTeam.build(AgentGraph(3, [(1, 2), (2, 3)]), START.view(3, 4), torch.tensor(NEW_TARGET, dtype=F64),
                                        self.targets8, pairs=[(1, 2)], final_cost=partial(DistanceFinalCost, scale=scale),
                                        offsets=False)  # fmt: skip
        self.q, self.h8, self.scale = self.paper.running[2], self.paper.final[2], scale
        self.h1 = self.single_task(torch.tensor(NEW_TARGET, dtype=F64))
        self.start, self.disturbance = START, torch.tensor(DISTURBANCE * 3, dtype=F64)

    def single_task(self, target):
        return self.paper.final_costs(target[None])[2]

    # ours
    def ours(self, final_cost, generator, compile=False):
        est = PathIntegralEstimator(self.team, self.noise, final_cost, horizon=self.T, dt=self.dt,
                                    n_rollouts=self.K, running_cost=self.q, generator=generator, compile=compile)
        return RecedingHorizonController(est)

    # theirs
    def _dynamics(self, state, action):
        return euler_maruyama_step(self.team, state, 0.0, action, self.dt)

    def _running(self, state, action):
        return self.q(state) * self.dt

    def theirs(self, final_cost):
        return MPPI(
            self._dynamics, self._running, 12, self.noise.covariance / self.dt, num_samples=self.K, horizon=self.T,
            lambda_=self.lam, terminal_state_cost=lambda states, actions: final_cost(states[..., -1, :])[0],
            U_init=torch.zeros(self.T, 6, dtype=F64), u_init=torch.zeros(6, dtype=F64),
        )

    def theirs_batched(self):
        """MPPI_Batched over the 8 tasks: it has no final-cost hook, so h^n is added at the last step."""
        T, K, n = self.T, self.K, 8
        task = torch.arange(n)

        def running(state, action, t):
            cost = self.q(state) * self.dt
            if t == T - 1:
                h = self.h8(state.view(n, K, 12))  # (F, N, K): task f on env n; keep f == n
                cost = cost + h[task, task].reshape(-1)
            return cost

        return MPPI_Batched(
            lambda s, a, t: self._dynamics(s, a), running, 12, self.noise.covariance / self.dt, n, num_samples=K,
            horizon=T, lambda_=self.lam, step_dependent_dynamics=True, u_init=torch.zeros(6, dtype=F64),
        )


def median_times(fns: dict, repeats: int, warmup: int = 3, consecutive: int = 1) -> dict:
    """Median seconds per call of each function, timed interleaved so that load from other
    processes falls on every side alike: in each round every function makes ``consecutive`` calls
    in a row, in an order rotated from one round to the next, so that no function always runs
    right after the same other one. ``consecutive > 1`` times the calls as a control loop makes
    them, one update after another on warm caches; with 1, each call follows another side's."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    names = list(fns)
    for r in range(repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            for _ in range(consecutive):
                start = time.perf_counter()
                fns[name]()
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) for name, ts in times.items()}


# Calls of one update in a row per round, for the timings "as a control loop calls it".
CONSECUTIVE = 5


def update_times(w: Workload, repeats: int, consecutive: int = 1) -> dict:
    """Median seconds per control update at F = 1 and F = 8 on both sides (see the module doc),
    ``consecutive`` calls of each in a row per round (:func:`median_times`).

    Each comparison is timed in rounds of its own contenders: ``MPPI_Batched`` faults in about
    22 MB of fresh pages a call (5 500 faults measured), which evicts the caches of whatever runs
    next; in the same rounds as it, the library's F = 1 update was measured at 2.3 ms against
    1.9 ms in rounds of the two F = 1 updates alone.
    """
    ours1 = w.ours(w.h1, torch.Generator().manual_seed(0))
    compiled1 = w.ours(w.h1, torch.Generator().manual_seed(0), compile=True)
    theirs1 = w.theirs(w.h1)
    first = {"f1_compile_first_call_s": timed_once(lambda: compiled1.act(START, 0.0))}
    f1 = median_times({"ours1": lambda: ours1.act(START, 0.0), "ours1_compiled": lambda: compiled1.act(START, 0.0),
                       "theirs1": lambda: theirs1.command(START)}, repeats, consecutive=consecutive)
    ours8 = w.ours(w.h8, torch.Generator().manual_seed(0)).estimator
    compiled8 = w.ours(w.h8, torch.Generator().manual_seed(0), compile=True).estimator
    plan = torch.zeros(w.T, 6, dtype=F64)
    theirs8 = [w.theirs(w.single_task(target)) for target in w.targets8]
    batched = w.theirs_batched()
    start8 = START.expand(8, 12)
    first["f8_compile_first_call_s"] = timed_once(lambda: compiled8.estimate(START, 0.0, proposal=plan))
    return first | f1 | median_times({
        "ours8": lambda: ours8.estimate(START, 0.0, proposal=plan),
        "ours8_compiled": lambda: compiled8.estimate(START, 0.0, proposal=plan),
        "theirs8_separate": lambda: [c.command(START) for c in theirs8],
        "theirs8_batched": lambda: batched.command(start8),
    }, repeats, consecutive=consecutive)


def timed_once(fn) -> float:
    """Seconds of one call (a compiled update's first: its compile)."""
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def update_ratios(t: dict) -> dict:
    """F = 1 and F = 8 ratios theirs/ours of :func:`update_times`' medians (F = 8 against the faster
    of theirs), for the default update and for ``compile=True``'s."""
    theirs8 = min(t["theirs8_separate"], t["theirs8_batched"])
    return {"f1_ratio_theirs_over_ours": t["theirs1"] / t["ours1"],
            "f8_ratio_theirs_over_ours": theirs8 / t["ours8"],
            "f1_ratio_theirs_over_ours_compiled": t["theirs1"] / t["ours1_compiled"],
            "f8_ratio_theirs_over_ours_compiled": theirs8 / t["ours8_compiled"]}


def episode(w, act, n_steps: int, seed: int) -> float:
    """Closed loop of ``w``'s system under its plant disturbance; cost ∫(q + ½uᵀRu)dt + h."""
    gen = torch.Generator().manual_seed(10_000 + seed)
    disturbance = torch.randn(n_steps, w.noise.nu, generator=gen, dtype=F64) * w.disturbance / math.sqrt(w.dt)
    x, states, controls = w.start.clone(), [w.start], []
    for n in range(n_steps):
        u = act(x, n * w.dt)
        controls.append(u)
        x = euler_maruyama_step(w.team, x, n * w.dt, u + disturbance[n], w.dt)
        states.append(x)
    return path_cost(torch.stack(states), torch.stack(controls), w.dt, w.q, w.noise.control_weight, w.h1)[0].item()


class LinearWorkload:
    """A 2-state linear system (a damped double integrator, one control), quadratic costs, both sides alike."""

    def __init__(self, n_rollouts: int = 500, horizon: int = 15, dt: float = 0.05, lam: float = 1.0):
        self.K, self.T, self.dt, self.lam = n_rollouts, horizon, dt, lam
        self.team = LinearSDE(torch.tensor([[0.0, 1.0], [0.0, -0.2]], dtype=F64), torch.tensor([[0.0], [1.0]], dtype=F64))
        self.noise = ControlNoise(torch.tensor([1.0], dtype=F64), lam)
        self.q = QuadraticCost(torch.diag(torch.tensor([1.0, 0.1], dtype=F64)))
        self.h1 = QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), diagonal=torch.tensor([10.0, 1.0], dtype=F64))
        self.start, self.disturbance = torch.tensor([1.0, 0.0], dtype=F64), torch.tensor([0.1], dtype=F64)

    def ours(self, generator):
        est = PathIntegralEstimator(self.team, self.noise, self.h1, horizon=self.T, dt=self.dt, n_rollouts=self.K,
                                    running_cost=self.q, generator=generator)  # fmt: skip
        return RecedingHorizonController(est)

    def theirs(self):
        return MPPI(
            lambda s, a: euler_maruyama_step(self.team, s, 0.0, a, self.dt), lambda s, a: self.q(s) * self.dt, 2,
            self.noise.covariance / self.dt, num_samples=self.K, horizon=self.T, lambda_=self.lam,
            terminal_state_cost=lambda states, actions: self.h1(states[..., -1, :])[0],
            U_init=torch.zeros(self.T, 1, dtype=F64), u_init=torch.zeros(1, dtype=F64),
        )


def linear_system(quick: bool) -> dict:
    """(d) the 2-state linear system: update times and the closed-loop cost ratio with its CI."""
    w = LinearWorkload()
    repeats, seeds, steps = (10, 5, 40) if quick else (50, 20, 100)
    ours, theirs = w.ours(torch.Generator().manual_seed(0)), w.theirs()
    t = median_times({"ours": lambda: ours.act(w.start, 0.0), "theirs": lambda: theirs.command(w.start)}, repeats)
    ours_cost, theirs_cost = [], []
    for seed in range(seeds):
        controller = w.ours(torch.Generator().manual_seed(seed))
        ours_cost.append(episode(w, lambda x, t, c=controller: c.act(x, t).control, steps, seed))
        torch.manual_seed(seed)  # pytorch-mppi samples from torch's global generator
        mppi = w.theirs()
        theirs_cost.append(episode(w, lambda x, t, m=mppi: m.command(x), steps, seed))
    ratio, lo, hi = bootstrap_ratio(ours_cost, theirs_cost)
    return {"workload": {"nx": 2, "nu": 1, "K": w.K, "horizon": w.T, "dt": w.dt, "lam": w.lam}, "update_s": t,
            "f1_ratio_theirs_over_ours": t["theirs"] / t["ours"],
            "closed_loop": {"seeds": seeds, "steps": steps, "ours_mean_cost": statistics.fmean(ours_cost),
                            "theirs_mean_cost": statistics.fmean(theirs_cost), "ratio_ours_over_theirs": ratio,
                            "ratio_ci95": [lo, hi]}}  # fmt: skip


def bootstrap_ratio(ours, theirs, n_boot=5000, seed=0):
    a, b = torch.tensor(ours, dtype=F64), torch.tensor(theirs, dtype=F64)
    idx = torch.randint(0, len(a), (n_boot, len(a)), generator=torch.Generator().manual_seed(seed))
    ratios = a[idx].mean(1) / b[idx].mean(1)
    lo, hi = torch.quantile(ratios, torch.tensor([0.025, 0.975], dtype=F64)).tolist()
    return (a.mean() / b.mean()).item(), lo, hi


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small K, few repeats, 5 seeds, short episodes")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--keep-freed-memory", action="store_true",
                        help="keep freed memory for reuse, as train/continuous.py does (process-wide: both sides run with it)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    kept = keep_freed_memory() if args.keep_freed_memory else False
    # Timings at 2 threads are only meaningful on an otherwise idle machine: OpenMP barriers on
    # shared cores cost milliseconds per op. The load averages go into the JSON line to show it.
    load_start = os.getloadavg()[0]
    quick = args.quick
    w = Workload(n_rollouts=128 if quick else 512, horizon=20, dt=0.1, lam=5.0)
    repeats, seeds, steps = (5, 5, 60) if quick else (30, 20, 150)

    t = update_times(w, repeats)
    t_ours1, t_theirs1, t_ours8 = t["ours1"], t["theirs1"], t["ours8"]
    t_theirs8_separate, t_theirs8_batched = t["theirs8_separate"], t["theirs8_batched"]
    # The same updates as a control loop calls them: CONSECUTIVE calls of each in a row, on warm caches.
    tc = update_times(w, max(1, repeats // CONSECUTIVE), consecutive=CONSECUTIVE)
    # The same update at train/continuous.py's defaults (configs/continuous/controller/path_integral.yaml
    # and Example 2's final-cost scale): few rollouts over the whole 20 s window.
    d = Workload(n_rollouts=16 if quick else 64, horizon=100, dt=0.2, lam=0.0125, sigma=(0.05, 0.025), scale=80.0)
    td = update_times(d, 3 if quick else 15)

    ours_cost, theirs_cost = [], []
    for seed in range(seeds):
        controller = w.ours(w.h1, torch.Generator().manual_seed(seed))
        ours_cost.append(episode(w, lambda x, t, c=controller: c.act(x, t).control, steps, seed))
        torch.manual_seed(seed)  # pytorch-mppi samples from torch's global generator
        mppi = w.theirs(w.h1)
        theirs_cost.append(episode(w, lambda x, t, m=mppi: m.command(x), steps, seed))
    ratio, lo, hi = bootstrap_ratio(ours_cost, theirs_cost)

    print(json.dumps({
        "bench": "continuous", "quick": quick, "dtype": "float64", "threads": torch.get_num_threads(), "keep_freed_memory": kept,
        "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
        "workload": {"subsystem": [1, 2, 3], "nx": 12, "nu": 6, "K": w.K, "horizon": w.T, "dt": w.dt, "lam": w.lam},
        "f1_update_s": {"ours": t_ours1, "ours_compiled": t["ours1_compiled"], "theirs": t_theirs1},
        "f8_update_s": {"ours": t_ours8, "ours_compiled": t["ours8_compiled"], "theirs_8_controllers": t_theirs8_separate,
                        "theirs_mppi_batched": t_theirs8_batched},
        "compile_first_call_s": {"f1": t["f1_compile_first_call_s"], "f8": t["f8_compile_first_call_s"]},
        **update_ratios(t),
        "consecutive_calls": {"calls_in_a_row": CONSECUTIVE, "update_s": tc, **update_ratios(tc)},
        "experiment_defaults": {
            "workload": {"K": d.K, "horizon": d.T, "dt": d.dt, "lam": d.lam, "sigma": d.sigma, "final_cost_scale": d.scale},
            "update_s": td,
            **update_ratios(td),
        },
        "closed_loop": {"seeds": seeds, "steps": steps, "ours_mean_cost": statistics.fmean(ours_cost),
                        "theirs_mean_cost": statistics.fmean(theirs_cost), "ratio_ours_over_theirs": ratio,
                        "ratio_ci95": [lo, hi]},
        "linear_2_state": linear_system(quick),
    }))


if __name__ == "__main__":
    main()
