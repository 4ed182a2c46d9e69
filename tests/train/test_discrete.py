"""train/discrete.py: composed configs, one default run, compose-from-saved, configuration errors."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from torch_lsoc.discrete import SolvedComponents

from .conftest import CONFIGS, EPISODES, ROOT, TINY, main_in_process

SUBSYSTEM_KEYS = {
    "agents", "n_joint", "n_boundary", "weights", "logz_start_components", "logz_start_composite",
    "composite_vs_direct_max_abs", "V_start_new_optimal", "V_start_composite_on_new", "gap",
    "basis_vs_resolved_max_abs", "converged", "phases",
}  # fmt: skip
SOLVING_PHASES = ["components", "boundary_basis", "resolve_new", "direct_composed", "policy_evaluation"]
EPISODE_KEYS = {"success_rate", "mean_steps", "mean_cost", "terminal_cells"}
POLICIES = ["component_1", "component_2", "kernel_composite", "basis_composite", "resolved_new"]
CELLS_KEY = re.compile(r"^\[(\[\d+,\d+\],)*\[\d+,\d+\]\]$")


def check_results(results: dict, policies: list[str], episodes: int) -> None:
    """The shape of results.json and its consistency checks."""
    assert set(results) == {"subsystems", "episodes", "timings", "converged", "config"}
    assert sorted(results["subsystems"]) == ["1", "2", "3"]
    assert results["converged"] is True
    solving = "resolved_new" in policies
    for sub in results["subsystems"].values():
        assert set(sub) == SUBSYSTEM_KEYS
        # Every iterative result is recorded; compose_from runs load the components instead of solving.
        assert sub["converged"] is True and all(p["converged"] for p in sub["phases"].values())
        phases = SOLVING_PHASES if solving else ["components", "boundary_basis", "policy_evaluation"]
        assert sorted(sub["phases"]) == sorted(phases)
        assert (sub["basis_vs_resolved_max_abs"] < 1e-8) if solving else sub["basis_vs_resolved_max_abs"] is None
        assert len(sub["weights"]) == len(sub["logz_start_components"]) == 2
        assert math.isclose(sum(sub["weights"]), 1.0, rel_tol=1e-12)
        numbers = [*sub["weights"], *sub["logz_start_components"]] + [sub[k] for k in SUBSYSTEM_KEYS if isinstance(sub[k], float)]
        assert all(math.isfinite(v) for v in numbers)
        assert sub["composite_vs_direct_max_abs"] < 1e-8
        assert sub["gap"] >= -1e-9
    assert list(results["episodes"]) == policies
    for summary in results["episodes"].values():
        assert set(summary) == EPISODE_KEYS
        assert 0 <= summary["success_rate"] <= 1 and math.isfinite(summary["mean_cost"]) and summary["mean_steps"] >= 0
        assert all(CELLS_KEY.match(k) for k in summary["terminal_cells"])
        assert sum(summary["terminal_cells"].values()) == episodes
    assert set(results["timings"]) == {"solve_components_s", "compose_s", "resolve_new_s"}


def test_default_run_writes_results_figures_components_and_tensorboard(default_run):
    run_dir, results = default_run
    check_results(results, POLICIES, EPISODES)
    assert all(v > 0 for v in results["timings"].values())
    assert results["config"]["name"] == "uav_grid" and results["config"]["episodes"] == EPISODES
    # docs/discrete_experiment.md: P = I cannot move the weights; the kernel composite ends on component 1's targets
    # (its composed final cost has its minima there); the basis composite reaches the new ones.
    assert all(sub["weights"] == pytest.approx([0.5, 0.5]) for sub in results["subsystems"].values())
    assert next(iter(results["episodes"]["kernel_composite"]["terminal_cells"])) == "[[2,2],[2,2],[4,5]]"
    assert next(iter(results["episodes"]["basis_composite"]["terminal_cells"])) == "[[2,3],[2,3],[5,5]]"
    assert results["episodes"]["component_1"]["success_rate"] > 0.9

    figures = {p.name for p in (run_dir / "figures").glob("*.png")}
    assert figures == {f"{name}.png" for name in POLICIES} | {"value_heatmap.png"}
    assert sorted(p.name for p in (run_dir / "components").iterdir()) == sorted(
        f"{kind}_subsystem_{j}.pt" for kind in ("tasks", "basis") for j in (1, 2, 3)
    )
    assert not list(run_dir.rglob("*.tmp"))
    (event_file,) = run_dir.glob("tensorboard/uav_grid__seed0/events.out.tfevents.*")
    events = EventAccumulator(str(event_file), size_guidance={"scalars": 0}).Reload()
    tags = events.Tags()
    residual = events.Scalars("residual/components/subsystem_2")
    assert len(residual) >= 2 and residual[-1].value < residual[0].value
    for tag in (
        "gap/subsystem_1",
        "weights/subsystem_2/component_1",
        "perf/kernel_composite/success_rate",
        "time/solve_components_s",
    ):
        assert tag in tags["scalars"]
    assert events.Scalars("perf/basis_composite/success_rate")[0].value == pytest.approx(
        results["episodes"]["basis_composite"]["success_rate"]
    )
    assert {"trajectories/kernel_composite", "value/heatmap"} <= set(tags["images"])
    hparams = plugin_data_pb2.HParamsPluginData.FromString(events.PluginTagToContent("hparams")["_hparams_/session_start_info"])
    assert {"kernel.precision", "tasks.new", "lam", "seed"} <= set(hparams.session_start_info.hparams)


def test_compose_from_saved_components_does_not_solve(default_run, discrete, compose_discrete, tmp_path, monkeypatch, capsys):
    run_dir, solved = default_run

    def no_solving(*args, **kwargs):
        raise AssertionError("compose_from must not solve")

    monkeypatch.setattr("torch_lsoc.discrete.solve", no_solving)  # what the solver config instantiates
    monkeypatch.setattr("torch_lsoc.studies._discrete.solve_basis", no_solving)  # what the study calls
    # The same task again, from the saved components: it reproduces the solving run (another task
    # and kernel, from the shell, in test_summarize.py).
    again = discrete.run(compose_discrete(f"compose_from={run_dir}", "episodes=5"), tmp_path / "again")
    assert "without solving" in capsys.readouterr().out
    check_results(again, POLICIES[:-1], 5)
    assert again["timings"]["solve_components_s"] is None and again["timings"]["resolve_new_s"] is None
    for j, sub in again["subsystems"].items():
        for key in ("weights", "logz_start_components", "logz_start_composite", "V_start_composite_on_new"):
            assert sub[key] == pytest.approx(solved["subsystems"][j][key], abs=1e-10)
        # Here the basis composite stands in for the re-solve: exact to round-off.
        assert sub["V_start_new_optimal"] == pytest.approx(solved["subsystems"][j]["V_start_new_optimal"], abs=1e-8)


def test_compose_from_in_float32(default_run, discrete, compose_discrete, tmp_path):
    run_dir, solved = default_run
    results = discrete.run(compose_discrete(f"compose_from={run_dir}", "dtype=float32", "episodes=5"), tmp_path)
    assert results["config"]["dtype"] == "float32"
    for j, sub in results["subsystems"].items():
        # float32 carries ~7 digits of the float64 log_z; the float32 policy evaluation's GMRES
        # tolerance is relative to values up to ~1.3e5 (obstacle states), ~0.1 at the start.
        assert sub["logz_start_composite"] == pytest.approx(solved["subsystems"][j]["logz_start_composite"], rel=1e-6)
        assert sub["gap"] == pytest.approx(solved["subsystems"][j]["gap"], abs=0.5)


def test_compose_from_another_problem_is_refused(default_run, discrete, compose_discrete, tmp_path):
    run_dir, _ = default_run
    for override, what in (
        ("world.obstacles=[[3,2]]", "running cost"),
        ("tasks.kappa=50", "component final costs"),
        ("lam=0.7", "lam"),
    ):
        with pytest.raises(discrete.ConfigError, match=f"solves another problem: its {what}"):
            discrete.run(compose_discrete(f"compose_from={run_dir}", override), tmp_path)
    assert not list(tmp_path.iterdir())


def option_overrides() -> list[str]:
    """Every option of the discrete groups; the continuous experiments (which share ``experiment/``
    and override ``/continuous/`` groups) are train/continuous.py's."""
    return [
        f"{group.name}={option.stem}"
        for group in sorted(CONFIGS.iterdir())
        if group.is_dir()
        for option in sorted(group.glob("*.yaml"))
        if "/continuous/" not in option.read_text()
    ]


@pytest.mark.parametrize(("entry", "experiment"), [("discrete", "new_target"), ("continuous", "uav_grid")])
def test_an_experiment_of_the_other_entry_point_is_one_clear_error(entry, experiment, tmp_path, capsys):
    assert main_in_process(entry, f"experiment={experiment}", f"hydra.run.dir={tmp_path}") == 2
    err = capsys.readouterr().err
    assert f"In 'experiment/{experiment}'" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("override", option_overrides())
def test_every_config_option_composes_and_builds(discrete, compose_discrete, override):
    exp = discrete.build(compose_discrete(override))
    assert sorted(exp.team.subsystems) == [1, 2, 3]


@pytest.mark.parametrize("method", ["auto", "fixed_point", "krylov"])
def test_every_solver_option_solves_the_components(default_run, discrete, compose_discrete, method):
    _, results = default_run
    exp = discrete.build(compose_discrete(f"solver={method}"))
    sub = exp.team.subsystems[1]
    h = torch.stack([exp.team.final_cost(1, c, exp.kappa) for c in exp.components])
    solution = exp.solver(sub.passive, sub.q, sub.boundary, h, exp.lam)
    assert solution.converged
    got = solution.log_z[(slice(None), *exp.start_state(1))].tolist()
    assert got == pytest.approx(results["subsystems"]["1"]["logz_start_components"], abs=1e-9)


def test_documented_overrides_compose(discrete, compose_discrete):
    cfg = compose_discrete(
        "lam=0.7", "world.obstacles=[[4,2],[3,4]]", "tasks.kappa=3", "kernel.precision=[1,4]",
        "tasks.new={1:[2,2],2:[2,3],3:[4,5]}", "tasks.components=[{1:[2,2],2:[2,2],3:[4,5]},{1:[3,3],2:[3,3],3:[5,4]}]",
        "seed=1", "episodes=200", "dtype=float32",
    )  # fmt: skip
    with pytest.warns(discrete.ConfigWarning, match=r"tasks.kappa = 3 does not exceed one step's running cost in subsystem\(s\) 1 \(>= 6.25\)"):
        exp = discrete.build(cfg)
    assert exp.lam == 0.7 and exp.kappa == 3 and exp.team.grid.obstacles == ((4, 2), (3, 4))
    assert exp.new == {1: (2, 2), 2: (2, 3), 3: (4, 5)} and exp.team.dtype == torch.float32
    assert exp.kernel.log_weights(exp.team, 1, exp.components, exp.new).exp().tolist() != pytest.approx([0.5, 0.5])
    assert compose_discrete("kernel.precision=2").kernel.precision == 2


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("world.obstacles=[[6,1]]", r"world: obstacle \[6, 1\] is outside the 5×5 grid"),
        ("tasks.new={1:[1,1],2:[2,3],3:[5,5]}", r"tasks.new: \[1, 1\] is not a goal cell of agent 1"),
        ("tasks.components=[{1:[2,2],2:[2,2],3:[4,4]}]", r"tasks.components\[0\]: \[4, 4\] is not a goal cell of agent 3"),
        ("world.obstacles=[[5,2]]", r"starts: agent 2 starts on the obstacle \[5, 2\]"),
        ("kernel.precision=[1,2,3]", "kernel: precision must be a positive scalar or a"),
        ("solver.method=newton", "solver.method must be one of"),
        ("+solver.tolerance=1e-3", "solver: got an unexpected keyword argument 'tolerance'"),
        ("graph.edges=[[1,3]]", "graph: the agent graph is disconnected"),
        ("episodes=0", "episodes must be >= 1"),
        ("seed=-1", r"seed must be an integer in \[0, 2\*\*63\), got -1"),
        ("seed=18446744073709551616", r"seed must be an integer in \[0, 2\*\*63\), got 18446744073709551616"),
        ("compose_from=/nonexistent", "compose_from: /nonexistent has no components/ folder"),
        ("solver.tol=0", r"solver.tol must be a positive finite number \(or None for the dtype's default\), got 0"),
        ("solver.max_iter=0", "solver.max_iter must be an integer >= 1, got 0"),
        ("world.rows=5.7", "world: a grid needs integer rows, cols >= 1, got 5.7×5"),
        ("world.obstacles=[[3.9,2]]", r"world: obstacle \[3.9, 2\] must be two integers \(row, col\)"),
        ("world={_target_:torch_lsoc.models.GridWorld,rows:1000,cols:1000}",
         r"world: subsystem 2 \(agents 1, 2, 3\) has 1000000\^3 = 1e\+18 joint states; .* need at least [\d.e+]+ PB, and cpu has "),
    ],
)
def test_configuration_errors_are_raised_before_anything_runs(discrete, compose_discrete, tmp_path, override, message):
    with pytest.raises(discrete.ConfigError, match=message):
        discrete.run(compose_discrete(override), tmp_path)
    assert not list(tmp_path.iterdir())


def test_misspelt_keys_fail_at_composition(compose_discrete):
    for override in ("episdoes=3", "tasks.kapa=3", "world.obstcles=[[1,1]]", "dtype=float16"):
        with pytest.raises(ConfigCompositionException):
            compose_discrete(override)


def run_cli(*args: str, shell: bool = False) -> subprocess.CompletedProcess:
    """train/discrete.py as a user runs it; ``shell``: one bash command line (the shell splits and expands it)."""
    argv = [sys.executable, "train/discrete.py", *args]
    command = ["bash", "-c", " ".join(argv)] if shell else argv
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["episdoes=3"], "error: Could not override 'episdoes'"),
        # Unquoted, bash brace-expands the dict into six words: refused with the fix; quoted, it is read.
        (["tasks.new={1:[1,1],2:[2,3],3:[5,5]}"], r"error: tasks.new: '1:\[1' is a piece of a dict override the shell brace-expanded"),
        (["'tasks.new={1:[1,1],2:[2,3],3:[5,5]}'"], r"error: tasks.new: \[1, 1\] is not a goal cell of agent 1"),
        (["world.obstacles=[[5,1]]"], r"error: starts: agent 1 starts on the obstacle \[5, 1\]"),
    ],
)
def test_cli_reports_configuration_errors_in_one_line(args, message, tmp_path):
    done = run_cli(*args, f"hydra.run.dir={tmp_path}", shell=True)
    assert done.returncode == 2, done.stderr
    assert re.fullmatch(message + r"[^\n]*\n", done.stderr), done.stderr
    assert not Path(tmp_path, "results.json").exists()


def test_default_kappa_does_not_warn(discrete, compose_discrete):
    with warnings.catch_warnings():
        warnings.simplefilter("error", discrete.ConfigWarning)
        discrete.build(compose_discrete())


def test_unconverged_solve_stops_the_run_in_one_line(tmp_path, capsys):
    assert main_in_process("discrete", *TINY, "solver.max_iter=2", "progress=false", f"hydra.run.dir={tmp_path}") == 2
    assert re.fullmatch(
        r"error: components: subsystem 1 did not converge \(2 iterations \(fixed_point\), error estimate inf > tol 1e-12, "
        r"residual [^)]*\); raise solver.max_iter \(now 2\) or loosen solver.tol \(now the dtype default\), or pass "
        r"allow_unconverged=true to keep going with its results marked converged: false\n",
        stderr := capsys.readouterr().err,
    ), stderr
    assert not (tmp_path / "results.json").exists() and not (tmp_path / "components").exists()


@pytest.mark.filterwarnings("ignore:.*did not converge")
def test_allow_unconverged_marks_every_result_and_composing_checks_it(discrete, compose_discrete, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(discrete, "write_figures", lambda *args: [])  # figures are not what this is about
    unconverged = ("solver.max_iter=2", "allow_unconverged=true")
    with pytest.warns(discrete.ConfigWarning, match=r"components: subsystem 1 did not converge .* going on"):
        results = discrete.run(compose_discrete(*TINY, *unconverged), tmp_path / "solved")
    assert results["converged"] is False
    for sub in results["subsystems"].values():
        assert sub["converged"] is False
        assert not sub["phases"]["components"]["converged"] and sub["phases"]["components"]["iterations"] == 2
        assert sub["phases"]["policy_evaluation"]["converged"]  # an exact evaluation of whatever policy it got
    report = capsys.readouterr().out
    assert "NOT CONVERGED (allow_unconverged=true; results.json says converged: false): components, subsystem 1: 2 iterations" in report
    assert "[NOT CONVERGED]" in report
    saved = SolvedComponents.load(tmp_path / "solved" / "components" / "tasks_subsystem_1.pt", allow_unconverged=True)
    assert saved.converged is False and saved.metadata["converged"] is False and saved.metadata["solve"].startswith("2 iterations")
    (event_file,) = (tmp_path / "solved").glob("tensorboard/tiny__seed0/events.out.tfevents.*")
    events = EventAccumulator(str(event_file), size_guidance={"scalars": 0}).Reload()
    assert events.Scalars("converged/subsystem_1/components")[0].value == 0.0
    assert events.Scalars("converged/subsystem_1/policy_evaluation")[0].value == 1.0

    compose = (f"compose_from={tmp_path / 'solved'}", "episodes=2")
    with pytest.raises(discrete.ConfigError, match=r"components: subsystem 1 did not converge \(2 iterations .*loaded from .*tasks_subsystem_1.pt\); re-solve them"):
        discrete.run(compose_discrete(*TINY, *compose), tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    with pytest.warns(discrete.ConfigWarning):
        again = discrete.run(compose_discrete(*TINY, *compose, "allow_unconverged=true"), tmp_path / "allowed")
    assert again["converged"] is False and again["subsystems"]["2"]["phases"]["boundary_basis"]["converged"] is False


def test_results_json_is_the_last_file_a_run_writes(discrete, compose_discrete, tiny_run, tmp_path, monkeypatch):
    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the run stops while it draws its figures

    monkeypatch.setattr(discrete, "write_figures", killed)
    with pytest.raises(KeyboardInterrupt):
        discrete.run(compose_discrete(*TINY, f"compose_from={tiny_run[0]}", "episodes=2"), tmp_path)
    assert (tmp_path / "tensorboard").exists() and not (tmp_path / "results.json").exists()


def _swap(components):
    tasks, basis = components / "tasks_subsystem_2.pt", components / "basis_subsystem_2.pt"
    tasks_bytes = tasks.read_bytes()
    tasks.write_bytes(basis.read_bytes())
    basis.write_bytes(tasks_bytes)


@pytest.mark.parametrize(
    ("damage", "override", "message"),
    [
        (_swap, None, r"tasks_subsystem_2.pt holds 'boundary basis' components where 'tasks' ones belong \(files swapped"),
        (lambda c: (c / "basis_subsystem_1.pt").write_bytes((c / "basis_subsystem_1.pt").read_bytes()[:300]), None,
         r"basis_subsystem_1.pt cannot be read as a torch_lsoc components file \(.*\): it is empty, truncated or not such a file"),
        (lambda c: (c / "tasks_subsystem_3.pt").write_bytes(b""), None, r"tasks_subsystem_3.pt cannot be read as a torch_lsoc components file"),
        (None, "graph.edges=[[1,2],[1,3]]", r"tasks_subsystem_1.pt solves another problem: its subsystem members \(graph\) differs"),
    ],
)
def test_compose_from_refuses_damaged_swapped_or_foreign_components(discrete, compose_discrete, tiny_run, tmp_path, damage, override, message):
    saved = tmp_path / "saved"
    shutil.copytree(tiny_run[0] / "components", saved / "components")
    if damage is not None:
        damage(saved / "components")
    with pytest.raises(discrete.ConfigError, match=f"^compose_from: .*{message}"):
        discrete.run(compose_discrete(*TINY, f"compose_from={saved}", *([override] if override else [])), tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["tasks.new={}"], r"error: tasks.new: an empty dict \{\} changes nothing \(Hydra merges a dict override"),
        (["cost.1.0.weight=1"], r"error: cost.1.0.weight: a dotted override cannot address the integer key 1 of cost"),
        (["tasks.new.1=[3,3]"], r"error: tasks.new.1: a dotted override cannot address the integer key 1 of tasks.new"),
        (["+cost.1.0.weight=1"], r"error: cost.1: cost has both the integer key 1 and the string key '1'"),
    ],
)
def test_overrides_hydra_would_misread_are_one_line(args, message, tmp_path, capsys):
    assert main_in_process("discrete", *args, f"hydra.run.dir={tmp_path}") == 2
    assert re.fullmatch(message + r"[^\n]*\n", stderr := capsys.readouterr().err), stderr
    assert not (tmp_path / "results.json").exists()


def test_warnings_and_errors_print_as_one_line_each(tmp_path, capsys):
    assert main_in_process("discrete", "tasks.kappa=3", "solver.max_iter=0", f"hydra.run.dir={tmp_path}") == 2
    warning, error = capsys.readouterr().err.splitlines()
    assert warning.startswith("warning: tasks.kappa = 3 does not exceed one step's running cost in subsystem(s) 1 (>= 6.25)")
    assert error == "error: solver.max_iter must be an integer >= 1, got 0"
