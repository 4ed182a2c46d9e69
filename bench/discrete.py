"""Bench: torch_lsoc's discrete solver vs classic solvers on the materialised joint matrix, one JSON line.

float64, torch on 2 threads; scipy's sparse matvec and SuperLU are single-threaded (numpy's
elementwise ops too), so the baselines use one core: that is how they run, not a handicap we add.

1. paper: the paper's subsystem {1, 2, 3} (docs/discrete_experiment.md: 15 625 joint states, 27 boundary states)
   with its 2 component tasks (κ = 100). Ours: one ``solve`` batched over F = 2 (method "auto" and
   "fixed_point"). Baseline: Z-iteration ``z_I ← D (P_II z_I + P_IB z_B)``, ``D = e^{-q_I/λ}``, in
   numpy on the materialised scipy CSR matrix, one task at a time, from ``z_I = 0`` until every state
   with Z > 0 changes by < 1e-10 in log. Best of ``repeats`` runs, interleaved. Agreement: max
   ``|Δ log_z|`` where ours ``log_z > -700`` (Z is 0 in float64 below ≈ -745).
2. direct: SuperLU (``splu``) of ``(I - D P_II) z_I = D P_IB z_B``, one task, in a child process
   capped at ``DIRECT_CAP_S``; past the cap it is re-run on the paper's subsystem {1, 2} instead
   and the JSON says so. Ratio against ours on the same task (F = 1) and against ours batched F = 2.
3. scale: 4 agents on 7×7 (5.76 M joint states), wind, q = 4 per joint state + 10 per pair on one
   cell, every agent's goal cells the 4 corners, F = 4 tasks (all agents to corner f, κ = 100);
   built by broadcasting, solved in a child process whose ``ru_maxrss`` is its peak memory, from
   ``-inf`` (``init=None``) and from ``init="above"`` (what the default ``"auto"`` picks there) in float64, and from ``init="above"`` in float32
   (its ``log_z`` compared with float64's, relative to 1 + |log_z|). ``--star``: also 5 agents on 5×5 (9.77 M joint
   states), F = 2, the same costs.
1b. batch: the paper's subsystem with F = 64 final costs (seeded, uniform in [0, 100] on the
   boundary) in one ``solve`` against F = 1 (the first of them): time per task, best of 7 interleaved
   (a 64-task solve measured 49–52 ms in quiet stretches and 75 ms as the best of 3 in a busy one).
1c. factors (in 1b's JSON): the F-task batch of 1b solved with its grid stencils (what GridTeam
   builds) and with the same matrices as general factors (PassiveFactor: dense matmul mode
   products), best of 1b's repeats, interleaved; at F = 2 both would take the dense path.
4. slow: 2 agents on 12×12, q = 0.05 per joint state, goals the corners, F = 4 corner tasks:
   iterations and time (best of 2, interleaved) of each method, and how far their ``log_z`` are
   apart (relative to 1 + |log_z|, the solver's own measure).

``--quick``: 2 repeats, sections 2 and 3 skipped, F = 16 in 1b, section 4 once on 8×8 with F = 2
(a smoke test).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import operator
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
from _baselines import ScaledSystem, direct_solve, materialise, materialised_bytes, z_iteration

from torch_lsoc import AgentGraph
from torch_lsoc.discrete import KroneckerPassive, PassiveFactor, solve
from torch_lsoc.models import GridObstacleCost, GridPairDistanceCost, GridTeam, GridWorld

F64 = torch.float64
KAPPA = 100.0
BASELINE_TOL = 1e-10
# Ours stops on a change relative to 1 + |log_z|; on the compared states |log_z| <= 700, so
# 1e-13 bounds the absolute log change by 7e-11: at least as strict as the baseline's 1e-10.
OURS_TOL = 1e-13
COMPARED_ABOVE = -700.0
DIRECT_CAP_S = 330
SCALE_LIMIT_S = 900


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def best_time(fn, repeats: int) -> tuple[float, object]:
    """Minimum wall time over ``repeats`` calls (load from other jobs only ever adds time)."""
    runs = [timed(fn) for _ in range(repeats)]
    return min(t for t, _ in runs), runs[-1][1]


def interleaved_best(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Best time and last result of each named call, the calls taking turns in every repeat
    so that load from other jobs hits every side alike, and in a rotated order from one repeat
    to the next, so that each side runs right after each other one (the call after the numpy
    baseline's long single-threaded run was measured about 1 ms slower, whichever it was)."""
    times, results = dict.fromkeys(fns, math.inf), {}
    names = list(fns)
    for r in range(repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            t, results[name] = timed(fns[name])
            times[name] = min(times[name], t)
    return times, results


def paper_subsystem(central: int):
    """Passive, q, boundary and the 2 component final costs ``(2, S..)`` of a paper subsystem."""
    grid = GridWorld(5, 5, [(3, 2), (4, 3), (2, 4)])
    goals = {1: [(2, 2), (3, 3), (2, 3)], 2: [(2, 2), (3, 3), (2, 3)], 3: [(4, 5), (5, 4), (5, 5)]}
    costs = {
        1: [GridPairDistanceCost(3.5, (1, 2)), GridObstacleCost()],
        2: [GridPairDistanceCost(3.5, (1, 2)), GridObstacleCost()],
        3: [GridObstacleCost(3.5)],
    }
    team = GridTeam(grid, AgentGraph(3, [(1, 2), (2, 3)]), goals, costs, dtype=F64)
    components = [{1: (2, 2), 2: (2, 2), 3: (4, 5)}, {1: (3, 3), 2: (3, 3), 3: (5, 4)}]
    sub = team.subsystems[central]
    h = torch.stack([team.final_cost(central, c, KAPPA) for c in components])
    return sub.passive, sub.q, sub.boundary, h


def corner_problem(size: int, n_agents: int, q_state: float, q_same_cell: float, n_tasks: int, dtype=F64):
    """``n_agents`` on a ``size×size`` wind grid, every agent's goals the 4 corners, task f: all
    agents to corner f. q = ``q_state`` per joint state + ``q_same_cell`` per pair on one cell.
    Everything by broadcasting over ``(S,)*k``; nothing joint is materialised but q, boundary, h.
    """
    grid = GridWorld(size, size)
    passive = KroneckerPassive([grid.wind_factor(dtype)] * n_agents)
    cells = torch.arange(grid.n_cells)

    def along(values, axis):
        shape = [1] * n_agents
        shape[axis] = -1
        return values.reshape(shape)

    q = torch.full((1,) * n_agents, q_state, dtype=F64)
    for a in range(n_agents):
        for b in range(a + 1, n_agents):
            q = q + q_same_cell * (along(cells, a) == along(cells, b)).to(F64)
    q = q.expand((grid.n_cells,) * n_agents).to(dtype).contiguous()
    corners = [(1, 1), (1, size), (size, 1), (size, size)]
    is_corner = torch.zeros(grid.n_cells, dtype=torch.bool)
    is_corner[[grid.index(c) for c in corners]] = True
    boundary = functools.reduce(operator.and_, (along(is_corner, a) for a in range(n_agents))).expand(q.shape).contiguous()
    coords = grid.coordinates(F64)
    dist = torch.stack([(coords - coords.new_tensor(c)).abs().sum(1) for c in corners[:n_tasks]])  # (F, S)
    h = sum(dist.reshape((n_tasks,) + (1,) * a + (-1,) + (1,) * (n_agents - 1 - a)) for a in range(n_agents))
    return passive, q, boundary, KAPPA * h.expand((n_tasks,) + q.shape).to(dtype).contiguous()


def max_diff(ours: np.ndarray, theirs: np.ndarray) -> float:
    """``max |ours - theirs|`` over states where ours ``log_z > -700`` (inf if theirs is not finite
    there, or if ours is NaN anywhere: a comparison must be able to fail)."""
    if np.isnan(ours).any():
        return math.inf
    compared = ours > COMPARED_ABOVE
    return float(np.abs(ours[compared] - theirs[compared]).max())


def rel_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max |a - b| / (1 + |b|)``, the solver's own measure: 0 where both are -inf, inf where one
    is NaN or only one is -inf."""
    a = a.double()
    both = torch.isneginf(a) & torch.isneginf(b)
    d = torch.where(both, 0.0, (a - b).abs() / (1 + b.abs()))
    return float(torch.nan_to_num(d, nan=math.inf).max())


def batch_section(n_tasks: int, repeats: int) -> dict:
    passive, q, boundary, _ = paper_subsystem(2)
    g = torch.Generator().manual_seed(0)
    h = torch.rand((n_tasks, *q.shape), generator=g, dtype=F64) * KAPPA
    solve(passive, q, boundary, h[:1])  # warm-up
    # "general": the same batch with the grids' matrices as general factors (dense matmul mode
    # products). At F = 2 both took the dense matmul path (below the stencil's 2^17 elements).
    general = KroneckerPassive([PassiveFactor(f.dense()) for f in passive.factors])
    times, sols = interleaved_best(
        {"F1": lambda: solve(passive, q, boundary, h[:1]), "batch": lambda: solve(passive, q, boundary, h),
         "general": lambda: solve(general, q, boundary, h)}, repeats
    )
    per_task = times["batch"] / n_tasks
    return {"F": n_tasks, "time_s": {"F1": times["F1"], f"F{n_tasks}": times["batch"], "per_task_batched": per_task},
            "ratio_F1_over_per_task_batched": times["F1"] / per_task,
            "iterations": {"F1": sols["F1"].iterations, "batch": sols["batch"].iterations},
            "max_rel_log_z_diff_task0": rel_diff(sols["batch"].log_z[:1], sols["F1"].log_z),
            "factors": {"stencil_s": times["batch"], "general_s": times["general"],
                        "ratio_general_over_stencil": times["general"] / times["batch"],
                        "max_rel_log_z_diff": rel_diff(sols["batch"].log_z, sols["general"].log_z)}}


def scaled_system(passive, q, boundary):
    return ScaledSystem(materialise(passive), q.numpy().ravel(), boundary.numpy().ravel(), 1.0)


def paper_section(repeats: int) -> dict:
    passive, q, boundary, h = paper_subsystem(2)
    start = time.perf_counter()
    system = scaled_system(passive, q, boundary)
    build_s = time.perf_counter() - start
    h_flat = h.numpy().reshape(h.shape[0], -1)

    def ours(method):
        return lambda: solve(passive, q, boundary, h, tol=OURS_TOL, method=method)

    def baseline():
        return [z_iteration(system, h_f, BASELINE_TOL) for h_f in h_flat]

    ours("auto")()  # warm-up: first calls pay torch's lazy initialisation
    times, results = interleaved_best(
        {"auto": ours("auto"), "fixed_point": ours("fixed_point"), "baseline": baseline}, repeats
    )
    # Same solve on 1 torch thread: on this shared 2-core machine OpenMP regions of small ops
    # (exp/log/matmul on 31 250 elements) can wait milliseconds for the second thread.
    torch.set_num_threads(1)
    one_thread, _ = best_time(ours("auto"), repeats)
    torch.set_num_threads(2)
    auto, fixed = results["auto"], results["fixed_point"]
    base_log_z = np.stack([lz for lz, _ in results["baseline"]])
    ours_log_z = auto.log_z.numpy().reshape(base_log_z.shape)
    return {
        "joint_states": passive.n_states, "boundary_states": int(boundary.sum()), "F": h.shape[0],
        "ours_tol": OURS_TOL, "baseline_tol_abs_log": BASELINE_TOL,
        "time_s": {"ours_auto_F2": times["auto"], "ours_fixed_point_F2": times["fixed_point"],
                   "baseline_z_iteration_2_tasks": times["baseline"], "ours_auto_F2_torch_1_thread": one_thread},
        "ratio_baseline_over_ours_auto": times["baseline"] / times["auto"],
        "ratio_baseline_over_ours_auto_torch_1_thread": times["baseline"] / one_thread,
        "ratio_baseline_over_ours_fixed_point": times["baseline"] / times["fixed_point"],
        "iterations": {"ours_auto": auto.iterations, "ours_auto_method": auto.method,
                       "ours_fixed_point": fixed.iterations,
                       "baseline_per_task": [it for _, it in results["baseline"]]},
        "max_abs_log_z_diff_vs_baseline": max_diff(ours_log_z, base_log_z),
        "max_abs_log_z_diff_fixed_point_vs_baseline": max_diff(fixed.log_z.numpy().reshape(base_log_z.shape), base_log_z),
        "compared_states_per_task": int((ours_log_z > COMPARED_ABOVE).sum(1).min()),
        "materialised_matrix": {"nnz_interior_rows": system.p_ii.nnz + system.p_ib.nnz, "build_s": build_s},
    }


def direct_child(central: int) -> dict:
    """Section 2 body, run in a child process so a slow factorisation can be capped."""
    passive, q, boundary, h = paper_subsystem(central)
    system = scaled_system(passive, q, boundary)
    h0 = h.numpy().reshape(h.shape[0], -1)[0]
    solve(passive, q, boundary, h[:1], tol=OURS_TOL)
    t_f1, ours_f1 = best_time(lambda: solve(passive, q, boundary, h[:1], tol=OURS_TOL), 3)
    t_f2, _ = best_time(lambda: solve(passive, q, boundary, h, tol=OURS_TOL), 3)
    start = time.perf_counter()
    log_z = direct_solve(system, h0)
    t_direct = time.perf_counter() - start
    return {
        "subsystem": list(range(1, 4)) if central == 2 else [1, 2], "joint_states": passive.n_states,
        "time_s": {"direct_1_task": t_direct, "ours_F1": t_f1, "ours_F2": t_f2},
        "ratio_direct_over_ours_F1": t_direct / t_f1,
        "ratio_direct_1_task_over_ours_F2": t_direct / t_f2,
        "max_abs_log_z_diff_vs_ours": max_diff(ours_f1.log_z.numpy().reshape(-1), log_z),
    }


def direct_section() -> dict:
    try:
        out = run_child(["direct", "2"], DIRECT_CAP_S)
        out["capped"] = False
    except subprocess.TimeoutExpired:
        out = run_child(["direct", "1"], DIRECT_CAP_S)
        out["capped"] = f"the {{1,2,3}} direct solve ran past {DIRECT_CAP_S} s; this is subsystem {{1,2}}"
    out["solver"] = "scipy.sparse.linalg.splu, permc_spec=NATURAL (fastest of NATURAL, MMD_AT_PLUS_A, COLAMD measured)"
    return out


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9  # ru_maxrss is KiB on Linux


def scale_child(agents: int, size: int, n_tasks: int, dtype_name: str, init: str, reference: str) -> dict:
    """Section 3 body in a fresh process: its peak RSS is this workload's (torch runtime included).

    ``reference``: a file to save float64's ``log_z`` to, or to compare float32's with.
    """
    dtype = getattr(torch, dtype_name)
    rss_start = rss_gb()
    start = time.perf_counter()
    passive, q, boundary, h = corner_problem(size, agents, q_state=4.0, q_same_cell=10.0, n_tasks=n_tasks, dtype=dtype)
    build_s = time.perf_counter() - start
    rss_built = rss_gb()
    start = time.perf_counter()
    sol = solve(passive, q, boundary, h, init=None if init == "minus_inf" else init)
    solve_s = time.perf_counter() - start
    out = {
        "agents": agents, "grid": f"{size}x{size}", "dtype": dtype_name, "init": init,
        "joint_states": passive.n_states, "boundary_states": int(boundary.sum()), "F": h.shape[0],
        "solve_s": solve_s, "build_s": build_s, "iterations": sol.iterations, "method": sol.method,
        "converged": sol.converged, "error_estimate": sol.error_estimate, "tol": sol.tol,
        "finite": bool(torch.isfinite(sol.log_z).all()),
        "peak_rss_gb": rss_gb(), "rss_after_import_gb": rss_start, "rss_after_build_gb": rss_built,
        "inputs_gb": (q.nbytes + boundary.nbytes + h.nbytes) / 1e9, "log_z_gb": sol.log_z.nbytes / 1e9,
        "materialised_csr_gb": materialised_bytes(passive) / 1e9,
    }
    if reference and dtype == F64:
        torch.save(sol.log_z, reference)
    elif reference:
        out["max_rel_log_z_diff_vs_float64"] = rel_diff(sol.log_z, torch.load(reference))
    return out


def scale_section(star: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        reference = os.path.join(tmp, "log_z_float64.pt")
        out = {name: run_child(["scale", "4", "7", "4", dtype, init, reference], SCALE_LIMIT_S)
               for name, dtype, init in (("float64", "float64", "minus_inf"), ("float64_above", "float64", "above"),
                                         ("float32_above", "float32", "above"))}
        if star:
            out["star_5_agents_5x5_float64"] = run_child(["scale", "5", "5", "2", "float64", "above", ""], SCALE_LIMIT_S)
    return out


def slow_section(quick: bool) -> dict:
    size, n_tasks, repeats = (8, 2, 1) if quick else (12, 4, 2)
    passive, q, boundary, h = corner_problem(size, 2, q_state=0.05, q_same_cell=0.0, n_tasks=n_tasks)
    solve(passive, q, boundary, h, method="krylov", max_iter=40)  # warm-up
    methods = ("fixed_point", "krylov", "auto")
    times, sols = interleaved_best(
        {m: functools.partial(solve, passive, q, boundary, h, method=m) for m in methods}, repeats
    )
    out = {"grid": f"{size}x{size}", "agents": 2, "q": 0.05, "F": n_tasks, "repeats": repeats}
    for m, sol in sols.items():
        out[m] = {"time_s": times[m], "iterations": sol.iterations, "method": sol.method,
                  "converged": sol.converged, "error_estimate": sol.error_estimate}
    log_z = {m: sol.log_z for m, sol in sols.items()}
    diffs = [(log_z[a] - log_z[b]).abs() / (1 + log_z[a].abs()) for a, b in (("fixed_point", "krylov"), ("auto", "fixed_point"))]
    out["max_rel_log_z_diff_between_methods"] = max(float(d.max()) for d in diffs)
    out["ratio_fixed_point_over_auto"] = out["fixed_point"]["time_s"] / out["auto"]["time_s"]
    return out


def run_child(args: list[str], timeout: float) -> dict:
    done = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True,
                          timeout=timeout, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 repeats; skip the direct solve and the scale case")
    parser.add_argument("--star", action="store_true", help="also solve 5 agents on 5x5 (9.77 M joint states)")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.child:
        kind = args.child[0]
        if kind == "direct":
            print(json.dumps(direct_child(int(args.child[1]))))
        else:
            agents, size, n_tasks, dtype, init, *reference = args.child[1:]
            print(json.dumps(scale_child(int(agents), int(size), int(n_tasks), dtype, init, reference[0] if reference else "")))
        return
    quick = args.quick
    result = {"bench": "discrete", "quick": quick, "dtype": "float64", "threads": torch.get_num_threads(),
              "torch": torch.__version__}
    result["load_avg_1_5_15_min_start"] = os.getloadavg()
    result["paper_3_agents"] = paper_section(repeats=2 if quick else 7)
    result["batch"] = batch_section(16 if quick else 64, repeats=2 if quick else 7)
    if not quick:
        result["direct"] = direct_section()
        result["scale_4_agents_7x7"] = scale_section(args.star)
    result["slow_mixing"] = slow_section(quick)
    result["load_avg_1_5_15_min_end"] = os.getloadavg()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
