"""Figures: grid worlds in the paper's style, value heat maps, and sweep summaries.

Built on :class:`matplotlib.figure.Figure` (no pyplot state), saved atomically as PNG.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from .results import write_bytes_atomic

Cell = tuple[int, int]


def agent_colours(n: int) -> list:
    """One distinct colour per agent (matplotlib's tab10 cycle)."""
    return [f"C{i % 10}" for i in range(n)]


def save_figure(figure: Figure, path: Path) -> Path:
    """``figure`` as a PNG at ``path``, written atomically."""
    FigureCanvasAgg(figure)
    return write_bytes_atomic(path, lambda f: figure.savefig(f, format="png", dpi=120, bbox_inches="tight"))


def _grid_axes(ax, rows: int, cols: int, obstacles: Sequence[Cell]) -> None:
    """Cells ``(r, c)`` as unit squares centred on ``(c, r)``, row 1 at the top; obstacles shaded."""
    ax.set_xlim(0.5, cols + 0.5)
    ax.set_ylim(rows + 0.5, 0.5)
    ax.set_aspect("equal")
    ax.set_xticks(range(1, cols + 1))
    ax.set_yticks(range(1, rows + 1))
    ax.set_xticks(np.arange(0.5, cols + 1), minor=True)
    ax.set_yticks(np.arange(0.5, rows + 1), minor=True)
    ax.grid(which="minor", color="0.6", linewidth=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    for r, c in obstacles:
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, facecolor="0.55", edgecolor="0.3", hatch="//", alpha=0.6, zorder=1))


def start_end_markers(ax, xy: np.ndarray, colour) -> None:
    """The paper's ``S`` and ``T`` discs at the first and last point of a path ``xy (T, 2)``."""
    for (x, y), letter in ((xy[0], "S"), (xy[-1], "T")):
        bbox = {"boxstyle": "circle,pad=0.2", "facecolor": colour, "edgecolor": "none"}
        ax.text(x, y, letter, color="white", fontsize=8, fontweight="bold", ha="center", va="center", zorder=5, bbox=bbox)


def grid_trajectories(
    rows: int,
    cols: int,
    obstacles: Sequence[Cell],
    paths: Mapping[int, Sequence[Cell]],
    targets: Mapping[int, Cell],
    title: str = "",
) -> Figure:
    """One sampled trajectory per agent on the grid, in the agent's colour, ``S`` at its start and
    ``T`` at its terminal cell (the paper's figures); its target cell is starred.

    Args:
        paths: ``{agent: [(r, c), ...]}`` cells visited, start first.
        targets: ``{agent: (r, c)}`` the task's target cells.
    """
    figure = Figure(figsize=(4.6, 4.6))
    ax = figure.add_subplot()
    _grid_axes(ax, rows, cols, obstacles)
    colours = agent_colours(max(paths))
    n = len(paths)
    for i, (agent, cells) in enumerate(sorted(paths.items())):
        colour = colours[agent - 1]
        # Agents sharing cells would hide each other: shift each one's line a little.
        shift = 0.18 * (i - (n - 1) / 2)
        xy = np.array([(c + shift, r + shift) for r, c in cells], dtype=float)
        ax.plot(xy[:, 0], xy[:, 1], "-o", color=colour, markersize=3, linewidth=2, alpha=0.85, label=f"UAV {agent}", zorder=3)
        start_end_markers(ax, xy, colour)
        r, c = targets[agent]
        ax.plot(c + shift, r + shift, marker="*", color=colour, markersize=13, markeredgecolor="k", zorder=4)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=n, frameon=False, fontsize=8)
    ax.set_title(title, fontsize=9)
    return figure


def grid_values(rows: int, cols: int, obstacles: Sequence[Cell], panels: Mapping[str, np.ndarray], title: str = "") -> Figure:
    """Heat maps of ``(rows, cols)`` values (e.g. ``V``), one panel each, values written in the cells."""
    figure = Figure(figsize=(3.4 * len(panels), 3.4), layout="constrained")
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, values) in zip(axes, panels.items(), strict=True):
        values = np.asarray(values, dtype=float)
        image = ax.imshow(values, cmap="viridis_r", extent=(0.5, cols + 0.5, rows + 0.5, 0.5))
        _grid_axes(ax, rows, cols, obstacles)
        for r in range(rows):
            for c in range(cols):
                dark = image.norm(values[r, c]) > 0.5  # viridis_r: high values are dark
                ax.text(
                    c + 1,
                    r + 1,
                    f"{values[r, c]:.0f}",
                    ha="center",
                    va="center",
                    fontsize=6,
                    color="w" if dark else "k",
                    zorder=2,
                )
        figure.colorbar(image, ax=ax, shrink=0.75)
        ax.set_title(name, fontsize=9)
    figure.suptitle(title, fontsize=10)
    return figure


def sweep_lines(labels: Sequence[str], panels: Mapping[str, Mapping[str, Sequence[float]]], xlabel: str) -> Figure:
    """One panel per quantity: ``{panel: {line: values per run}}`` against the runs' ``labels``."""
    figure = Figure(figsize=(5.0 * len(panels), 3.8))
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    x = np.arange(len(labels))
    for ax, (name, lines) in zip(axes, panels.items(), strict=True):
        for line, values in lines.items():
            ax.plot(x, values, "-o", label=line)
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    figure.tight_layout()
    return figure


def trials_figure(trials: Sequence[int], objective: Sequence[float], params: Mapping[str, Sequence[float]]) -> Figure:
    """A search's objective by trial, then against each numeric parameter (one panel each)."""
    figure = Figure(figsize=(4.5 * (1 + len(params)), 3.6))
    axes = figure.subplots(1, 1 + len(params), squeeze=False)[0]
    axes[0].plot(trials, objective, "o", color="C0")
    axes[0].set_xlabel("trial")
    for ax, (name, values) in zip(axes[1:], params.items(), strict=True):
        ax.plot(values, objective, "o", color="C1")
        ax.set_xscale("log" if min(values) > 0 and max(values) / min(values) > 20 else "linear")
        ax.set_xlabel(name)
    for ax in axes:
        ax.set_ylabel("objective")
        ax.grid(alpha=0.3)
    figure.tight_layout()
    return figure


def mode_bars(values: Mapping[str, float], xlabel: str, lines: Mapping[str, float] | None = None, title: str = "",
              xlim: tuple[float, float] | None = None) -> Figure:
    """One horizontal bar per mode (first at the top), with dashed vertical reference ``lines`` ``{label: x}``."""
    lines = lines or {}
    figure = Figure(figsize=(7.0, 0.3 * len(values) + 1.4))
    ax = figure.add_subplot()
    y = np.arange(len(values))[::-1]
    ax.barh(y, list(values.values()), color="C0", alpha=0.8)
    ax.set_yticks(y, list(values), fontsize=7)
    for i, (label, x) in enumerate(lines.items()):
        ax.axvline(x, color=f"C{i + 1}", linestyle="--", linewidth=1.2, label=label)
    if lines:
        ax.legend(fontsize=7, loc="lower right")
    if xlim is not None:
        ax.set_xlim(*xlim)
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return figure


def plane_trajectories(
    paths: Mapping[int, np.ndarray],
    targets: Mapping[int, Sequence[float]],
    circles: Sequence[Sequence[float]] = (),
    radius: float = 2.5,
    title: str = "",
) -> Figure:
    """Agents' paths in the plane in the paper's style: agents 1, 2, 3 red, blue, green (then
    tab10), ``S`` at the start and ``T`` at the end, each agent's target starred, and tolerance
    circles of ``radius`` (dashed) around the points in ``circles``.

    Args:
        paths: ``{agent: (n+1, 2)}`` positions, start first.
        targets: ``{agent: (x, y)}`` the task's target of each agent.
    """
    colours = {1: "red", 2: "blue", 3: "green"}
    figure = Figure(figsize=(5.0, 4.4))
    ax = figure.add_subplot()
    for centre in circles:
        ax.add_patch(Circle(tuple(centre), radius, fill=False, color="red", linestyle="--", linewidth=1.2, zorder=1))
    for agent, xy in sorted(paths.items()):
        colour = colours.get(agent, f"C{(agent - 1) % 10}")
        xy = np.asarray(xy, dtype=float)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, linewidth=1.6, alpha=0.9, label=f"UAV {agent}", zorder=3)
        start_end_markers(ax, xy, colour)
        tx, ty = targets[agent]
        ax.plot(tx, ty, marker="*", color=colour, markersize=12, markeredgecolor="k", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(paths), frameon=False, fontsize=8)
    ax.set_title(title, fontsize=9)
    return figure


def loss_curves(losses: Mapping[str, Sequence[float]], title: str = "") -> Figure:
    """Training losses per optimisation step, one line each, on a log scale."""
    figure = Figure(figsize=(6.4, 3.8))
    ax = figure.add_subplot()
    for name, values in losses.items():
        ax.plot(np.arange(1, len(values) + 1), values, label=name, linewidth=1)
    ax.set_yscale("log")
    return _line_plot_done(figure, ax, "optimisation step", "loss", title)


def team_closed_loop_costs(costs: Mapping[str, Mapping[str, Sequence[float]]], title: str = "") -> Figure:
    """The team closed-loop stage's cost per subsystem (``costs[kind][j]``: per step, over the value
    scale), one line each, on a linear scale (the paper's costs are offset and may be negative)."""
    figure = Figure(figsize=(6.4, 3.8))
    ax = figure.add_subplot()
    for i, (kind, per_subsystem) in enumerate(costs.items()):
        for k, (j, values) in enumerate(per_subsystem.items()):
            ax.plot(np.arange(1, len(values) + 1), values, color=f"C{i}", linestyle=("-", "--", ":", "-.")[k % 4], linewidth=1,
                    label=f"{kind}, subsystem {j}")
    return _line_plot_done(figure, ax, "optimisation step", "team closed-loop cost / value scale", title)


def success_by_round(success: Mapping[str, Sequence[Sequence[float]]], title: str = "") -> Figure:
    """Team success per round (``success[name][r][k]``: before round ``r + 1``, the last after the
    last round), one line per run ``k`` of each name."""
    figure = Figure(figsize=(6.4, 3.8))
    ax = figure.add_subplot()
    for i, (name, rounds) in enumerate(success.items()):
        for k, values in enumerate(zip(*rounds, strict=True)):
            ax.plot(np.arange(len(values)), values, "o-", color=f"C{i}", alpha=0.8, linewidth=1,
                    label=name if k == 0 else None)
    ax.set_ylim(-0.05, 1.05)
    ax.xaxis.get_major_locator().set_params(integer=True)
    return _line_plot_done(figure, ax, "team rounds trained", "team success", title)


def value_along_path(times: Sequence[float], learned: Sequence[Sequence[float]], sampled: Sequence[Sequence[float]],
                     title: str = "") -> Figure:
    """``V`` along a path per task: learned (solid) against sampled (dashed), one colour per task."""
    figure = Figure(figsize=(6.4, 3.8))
    ax = figure.add_subplot()
    for f, (a, b) in enumerate(zip(learned, sampled, strict=True)):
        ax.plot(times, a, "-", color=f"C{f}", label=f"task {f + 1}: learned")
        ax.plot(times, b, "--", color=f"C{f}", label=f"task {f + 1}: sampled")
    return _line_plot_done(figure, ax, "t (s)", "V", title)


def _line_plot_done(figure: Figure, ax, xlabel: str, ylabel: str, title: str) -> Figure:
    """Labels, grid, legend and title of a one-axes line plot."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return figure


def success_grid(xs: Sequence[float], ys: Sequence[float], success: Sequence[Sequence[float]], components: Sequence[Sequence[float]],
                 new: Sequence[float], title: str = "") -> Figure:
    """Success rate at a grid of targets (``success[i][k]`` at ``(xs[k], ys[i])``), component targets as
    squares and the new target as a star."""
    figure = Figure(figsize=(5.4, 4.2))
    ax = figure.add_subplot()
    values = np.asarray(success, dtype=float)
    dx = (xs[1] - xs[0]) / 2 if len(xs) > 1 else 0.5
    dy = (ys[1] - ys[0]) / 2 if len(ys) > 1 else 0.5
    image = ax.imshow(values, origin="lower", cmap="viridis", vmin=0, vmax=1, aspect="auto",
                      extent=(xs[0] - dx, xs[-1] + dx, ys[0] - dy, ys[-1] + dy))
    for i, y in enumerate(ys):
        for k, x in enumerate(xs):
            ax.text(x, y, f"{values[i, k]:.2f}", ha="center", va="center", fontsize=7, color="w" if values[i, k] < 0.5 else "k")
    for c in components:
        ax.plot(*c, "s", color="C1", markersize=9, markeredgecolor="k", label="component target")
    ax.plot(*new, "*", color="C3", markersize=14, markeredgecolor="k", label="new target")
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    ax.legend(unique.values(), unique.keys(), fontsize=7, loc="upper left")
    figure.colorbar(image, ax=ax, label="success rate")
    ax.set_xlabel("target x (m)")
    ax.set_ylabel("target y (m)")
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return figure
