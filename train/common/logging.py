"""Tensorboard runs: namespaced scalars (``perf/…``, ``gap/…``), per-iteration series, figures and
hyper-parameters in the same run, so a sweep's runs compare in the HParams view."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as hparams_summary


def run_name(experiment: str, seed: int) -> str:
    """``experiment__seed``: readable in tensorboard's run list, beside the run folder's own name
    (its time and pid). Without a time of its own, every attempt of a run logs into its one run:
    a rerun replaces it (common.rundir), a resumed train/desirability.py run continues it."""
    return f"{experiment}__seed{seed}"


def select(config: Mapping, keys: Sequence[str]) -> dict[str, object]:
    """``{"a.b": config["a"]["b"]}`` for dotted ``keys`` of a nested dict (None where absent)."""
    out = {}
    for key in keys:
        node = config
        for part in key.split("."):
            node = node.get(part) if isinstance(node, Mapping) else None
        out[key] = node
    return out


def hparam_value(value):
    """Tensorboard takes numbers, strings and bools as hyper-parameters; anything else as text."""
    if value is None:
        return "None"
    return value if isinstance(value, (bool, int, float, str)) else str(value)


class TensorboardRun:
    """One tensorboard run in ``log_dir``.

    Args:
        log_dir: the run's folder (created).
    """

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(str(self.log_dir))

    def scalars(self, values: Mapping[str, float], step: int = 0) -> None:
        """``{tag: value}`` at ``step``; tags are namespaced by the caller (``perf/…``)."""
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def series(self, tag: str) -> Callable[[int, float], None]:
        """A ``callback(step, value)`` that logs one scalar per call (e.g. a solver's residual)."""
        return lambda step, value: self.writer.add_scalar(tag, value, step)

    def figure(self, tag: str, figure) -> None:
        self.writer.add_figure(tag, figure, close=False)

    def hparams(self, hparams: Mapping[str, object], metrics: Mapping[str, float]) -> None:
        """Hyper-parameters and the metrics the HParams view compares them by, written into this
        run (not a sub-run, as ``SummaryWriter.add_hparams`` would): the view reads each metric
        from this run's scalar of the same tag, so log the metrics with :meth:`scalars` too."""
        experiment, start, end = hparams_summary({k: hparam_value(v) for k, v in hparams.items()}, dict(metrics))
        file_writer = self.writer._get_file_writer()
        for summary in (experiment, start, end):
            file_writer.add_summary(summary)

    def close(self) -> None:
        self.writer.close()


def print_outputs(results_path: Path, figures: Sequence[Path], log_dir: Path) -> None:
    """Where a run's results.json, figures and tensorboard logs went (every entry point's last lines)."""
    print(f"results:     {results_path}")
    print(f"figures:     {results_path.parent / 'figures'} ({len(figures)} PNGs)")
    print(f"tensorboard: tensorboard --logdir {log_dir.parent}")
