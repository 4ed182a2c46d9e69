"""Fixtures for the entry points in train/: their modules, composed configs, one default run."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "train"
CONFIGS = ROOT / "configs"
# Few episodes keep the suite quick; the deterministic results do not depend on them.
EPISODES = 40
# tests/train/configs/experiment/tiny.yaml: the discrete experiment on a 3×3 grid (runs in seconds).
TINY = [f"hydra.searchpath=[file://{ROOT / 'tests' / 'train' / 'configs'}]", "experiment=tiny"]

if str(TRAIN) not in sys.path:
    sys.path.insert(0, str(TRAIN))  # the entry points import their helpers as `common`


def load_entry_point(name: str):
    """``train/<name>.py`` as a module, under a name no test package can shadow."""
    module_name = f"train_{name}"
    if module_name not in sys.modules:
        spec = importlib.util.spec_from_file_location(module_name, TRAIN / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[module_name] = module  # before exec: dataclass annotations resolve through it
        spec.loader.exec_module(module)
    return sys.modules[module_name]


def compose_entry(name: str, *overrides: str):
    """``train/<name>.py``'s configuration, quick and without progress bars, with ``overrides``."""
    load_entry_point(name)  # registers its config schema
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(name, overrides=["progress=false", "quick=true", *overrides])


@pytest.fixture(scope="session")
def discrete():
    return load_entry_point("discrete")


@pytest.fixture(scope="session")
def compose_discrete(discrete):
    """``compose_discrete(*overrides)``: configs/discrete.yaml composed with Hydra's compose API."""

    def compose_with(*overrides: str):
        with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
            return compose("discrete", overrides=["progress=false", *overrides])

    return compose_with


@pytest.fixture(scope="session")
def default_run(discrete, compose_discrete, tmp_path_factory):
    """The default experiment (experiment=uav_grid), shrunk to a few episodes: ``(run_dir, results)``."""
    run_dir = tmp_path_factory.mktemp("default_run")
    results = discrete.run(compose_discrete(f"episodes={EPISODES}"), run_dir)
    return run_dir, results


@pytest.fixture(scope="session")
def tiny_run(discrete, compose_discrete, tmp_path_factory):
    """The tiny discrete experiment, solved: ``(run_dir, results)`` (its components compose later)."""
    run_dir = tmp_path_factory.mktemp("tiny_run")
    with pytest.MonkeyPatch.context() as monkeypatch:
        without_figures(monkeypatch)
        return run_dir, discrete.run(compose_discrete(*TINY), run_dir)


def run_entry_point(name: str, *args: str, prelude: str = "", timeout: float = 120) -> subprocess.CompletedProcess:
    """``python train/<name>.py ARGS`` as a user runs it, after the Python statements ``prelude``
    (e.g. a patch that fakes a fault); from the repository root."""
    script = f"import runpy, sys\nsys.path.insert(0, {str(TRAIN)!r})\n{prelude}\nsys.argv = {[str(TRAIN / f'{name}.py'), *args]!r}\n"
    script += f"runpy.run_path({str(TRAIN / f'{name}.py')!r}, run_name='__main__')\n"
    return subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def main_in_process(name: str, *args: str) -> int:
    """``train/<name>.py ARGS`` through its ``main()`` in this process (no interpreter start-up);
    the exit code. Its stdout and stderr go to this process's, for ``capsys``."""
    module, argv = load_entry_point(name), sys.argv
    sys.argv = [str(TRAIN / f"{name}.py"), *args]
    try:
        module.main()
    except SystemExit as exit_:
        return 0 if exit_.code is None else exit_.code
    finally:
        sys.argv = argv
    return 0


def without_figures(monkeypatch) -> None:
    """Skip train/discrete.py's figures (most of a tiny run's time) where they are not under test."""
    monkeypatch.setattr(load_entry_point("discrete"), "write_figures", lambda *args: [])
