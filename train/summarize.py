"""Summarise a sweep: every run's ``results.json`` as one table row (CSV + printed) and a plot of
chosen quantities against the swept value(s).

    python train/discrete.py -m kernel.precision=[1,1],[1,4],[4,1],[0.25,1]
    python train/summarize.py multirun/discrete/uav_grid/DATE_TIME

Columns are the flattened numeric leaves of ``results.json`` (``subsystems.2.gap``,
``episodes.kernel_composite.success_rate``, ...) after the swept overrides; the printed table and
the plot show the columns whose dotted name contains one of ``--show`` as a component.
Writes ``summary.csv`` and ``summary.png`` into the sweep folder.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

from common.config import EXIT_CONFIG_ERROR
from common.plots import save_figure, sweep_lines
from common.results import flatten, load_runs, swept, write_atomic

DEFAULT_SHOW = ("weights", "gap", "success_rate")
DEFAULT_SKIP = ("config", "terminal_cells", "timings")


def table(sweep_dir: Path, skip: tuple[str, ...]) -> tuple[list[str], list[str], list[dict]]:
    """``(swept keys, metric columns, rows)``; a row maps ``run``, the swept keys and the metrics."""
    runs = load_runs(sweep_dir)
    if not runs:
        raise FileNotFoundError(f"no results.json under {sweep_dir}")
    keys = swept(runs)
    rows, columns = [], {}
    for run in runs:
        metrics = flatten(run.results, skip=skip)
        columns.update(dict.fromkeys(metrics))
        rows.append({"run": str(run.path.relative_to(sweep_dir)), **{k: run.overrides.get(k, "") for k in keys}, **metrics})
    return keys, list(columns), rows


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


def plot(path: Path, keys: list[str], columns: list[str], rows: list[dict], show: tuple[str, ...]) -> None:
    labels = [" ".join(row[k] for k in keys) or row["run"] for row in rows]
    panels = {}
    for name in show:
        lines = {c: [row.get(c, float("nan")) for row in rows] for c in columns if name in c.split(".")}
        if lines:
            panels[name] = lines
    if panels:
        save_figure(sweep_lines(labels, panels, ", ".join(keys) or "run"), path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_dir", type=Path, help="a Hydra multirun folder (or any folder of runs)")
    parser.add_argument("--show", nargs="+", default=list(DEFAULT_SHOW), help="name components of the columns to print and plot")
    parser.add_argument("--skip", nargs="+", default=list(DEFAULT_SKIP), help="results.json subtrees left out of the table")
    args = parser.parse_args(argv)
    try:
        keys, columns, rows = table(args.sweep_dir, tuple(args.skip))
    except FileNotFoundError as err:
        sys.stderr.write(f"error: {err}\n")
        sys.exit(EXIT_CONFIG_ERROR)
    show = tuple(args.show)
    write_csv(args.sweep_dir / "summary.csv", ["run", *keys, *columns], rows)
    print_table(["run", *keys, *shown(columns, show)], rows)
    plot(args.sweep_dir / "summary.png", keys, shown(columns, show), rows, show)
    print(f"table: {args.sweep_dir / 'summary.csv'}")
    print(f"plot:  {args.sweep_dir / 'summary.png'}")


if __name__ == "__main__":
    main()
