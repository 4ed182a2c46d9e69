"""Summarise a sweep: every run's ``results.json`` as one table row (CSV + printed) and a plot of
chosen quantities against the swept value(s).

    python train/discrete.py -m kernel.precision=[1,1],[1,4],[4,1],[0.25,1]
    python train/summarize.py multirun/discrete/uav_grid/DATE_TIME

Columns are the flattened numeric leaves of ``results.json`` (``subsystems.2.gap``,
``episodes.kernel_composite.success_rate``, ...) after the swept configuration keys, whose values
come from each run's own ``results.json``; the printed table and the plot show the columns whose
dotted name contains one of ``--show`` as a component. Writes ``summary.csv`` and ``summary.png``
into the sweep folder.

Every run whose configuration names an ``objective`` (the number its task returns) gets an
``objective`` column. An Optuna sweep (``-m hydra/sweeper=discrete_precision``) also prints its
best trial and plots every trial's objective and parameters (``trials.png``). Sweeps from every
launcher read alike (basic, joblib, Ray, submitit: the folders are the same).

A sweep with jobs that did not finish (failed, killed, still running: no ``results.json``) is
summarised as far as it got, its unfinished jobs are named on stderr, and the exit code is 1
(``--allow-unfinished``: 0; where none finished, they are named and the exit code is 1). A
``results.json`` that cannot be read is one line, exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

from common.config import EXIT_CONFIG_ERROR, EXIT_RUN_FAILED
from common.plots import save_figure, sweep_lines, trials_figure
from common.results import RESULTS_NAME, Run, flatten, load_runs, objective, swept, swept_values, write_atomic
from common.sweep import optuna_best, unfinished_jobs

DEFAULT_SHOW = ("objective", "weights", "gap", "success_rate")
DEFAULT_SKIP = ("config", "terminal_cells", "timings")


def table(sweep_dir: Path, runs: list[Run], skip: tuple[str, ...]) -> tuple[list[str], list[str], list[dict]]:
    """``(swept keys, metric columns, rows)`` of the sweep's finished ``runs``; a row maps ``run``,
    the swept keys and the metrics."""
    if not runs:
        raise FileNotFoundError(f"no results.json under {sweep_dir}")
    keys = swept(runs)
    rows, columns = [], {}
    for run in runs:
        metrics = flatten(run.results, skip=skip)
        if "objective" in run.config:
            metrics = {"objective": run_objective(run.results, run.config["objective"]), **metrics}
        columns.update(dict.fromkeys(metrics))
        rows.append({"run": str(run.path.relative_to(sweep_dir)), **swept_values(run, keys), **metrics})
    return keys, list(columns), rows


def run_objective(results: dict, key: str) -> float:
    """The objective the run's task returned (NaN where its results do not hold it)."""
    try:
        return objective(results, key)
    except ValueError:
        return float("nan")


def report_best(sweep_dir: Path, runs: list[Run], rows: list[dict]) -> None:
    """An Optuna sweep's best trial (its ``optimization_results.yaml``) and ``trials.png``: each
    trial's objective, and against each searched parameter (the values its own overrides gave)."""
    best = optuna_best(sweep_dir)
    if best is None:
        return
    searched = {str(k): v for k, v in best["best_params"].items()}
    overrides = {str(run.path.relative_to(sweep_dir)): run.overrides for run in runs}
    trials = [row for row in rows if row["run"].isdigit()]
    found = [row["run"] for row in trials if all(overrides[row["run"]].get(k) == str(v) for k, v in searched.items())]
    params = ", ".join(f"{k}={v}" for k, v in searched.items())
    print(f"best trial: {found[0] if found else '(its folder is missing)'} ({params}), objective {best['best_value']:.6g}")
    values = {k: [_number(overrides[row["run"]].get(k)) for row in trials] for k in searched}
    figure = trials_figure([int(row["run"]) for row in trials], [row.get("objective", float("nan")) for row in trials],
                           {k: v for k, v in values.items() if all(x is not None for x in v)})
    print(f"trials:      {save_figure(figure, sweep_dir / 'trials.png')}")


def _number(text) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def shown(columns: list[str], show: tuple[str, ...]) -> list[str]:
    return [c for c in columns if any(part in show for part in c.split("."))]


def write_csv(path: Path, header: list[str], rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=header, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, text.getvalue())


def print_table(header: list[str], rows: list[dict]) -> None:
    cells = [[_format(row.get(h, "")) for h in header] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(header)]
    print("  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True)))
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))


def _format(value) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def plot(path: Path, keys: list[str], columns: list[str], rows: list[dict], show: tuple[str, ...]) -> Path | None:
    """The plot of the ``show`` columns at ``path``; None (and an earlier summary's plot removed,
    as it would stand beside this table as its own) where no column matches."""
    labels = [" ".join(row[k] for k in keys) or row["run"] for row in rows]
    panels = {}
    for name in show:
        lines = {c: [row.get(c, float("nan")) for row in rows] for c in columns if name in c.split(".")}
        if lines:
            panels[name] = lines
    if not panels:
        Path(path).unlink(missing_ok=True)
        return None
    return save_figure(sweep_lines(labels, panels, ", ".join(keys) or "run"), path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_dir", type=Path, help="a Hydra multirun folder (or any folder of runs)")
    parser.add_argument("--show", nargs="+", default=list(DEFAULT_SHOW), help="name components of the columns to print and plot")
    parser.add_argument("--skip", nargs="+", default=list(DEFAULT_SKIP), help="results.json subtrees left out of the table")
    parser.add_argument("--allow-unfinished", action="store_true", help="exit 0 even when some of the sweep's jobs did not finish")
    args = parser.parse_args(argv)
    try:
        runs = load_runs(args.sweep_dir)
        unfinished = unfinished_jobs(args.sweep_dir) or []
        if not runs and unfinished:  # a sweep whose every job failed: what went wrong is the news
            sys.stderr.write(f"error: none of the sweep's jobs finished (no {RESULTS_NAME} under {args.sweep_dir}): "
                             + "; ".join(item.describe() for item in unfinished) + "\n")
            sys.exit(EXIT_RUN_FAILED)
        keys, columns, rows = table(args.sweep_dir, runs, tuple(args.skip))
    except (FileNotFoundError, ValueError) as err:
        sys.stderr.write(f"error: {err}\n")
        sys.exit(EXIT_CONFIG_ERROR)
    show = tuple(args.show)
    write_csv(args.sweep_dir / "summary.csv", ["run", *keys, *columns], rows)
    print_table(["run", *keys, *shown(columns, show)], rows)
    plotted = plot(args.sweep_dir / "summary.png", keys, shown(columns, show), rows, show)
    print(f"table: {args.sweep_dir / 'summary.csv'}")
    print(f"plot:  {plotted}" if plotted else f"plot:  none (no column's name has a part among --show {' '.join(show)})")
    try:
        report_best(args.sweep_dir, runs, rows)
    except ValueError as err:
        sys.stderr.write(f"error: {err}\n")
        sys.exit(EXIT_CONFIG_ERROR)
    if unfinished:
        sys.stderr.write(
            f"warning: {len(unfinished)} of the sweep's jobs did not finish and are not in the table: "
            + "; ".join(item.describe() for item in unfinished) + "\n"
        )
        if not args.allow_unfinished:
            sys.exit(EXIT_RUN_FAILED)


if __name__ == "__main__":
    main()
