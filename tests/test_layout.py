"""The layout's import rules (README, Layout): what each folder may import."""

import ast
import importlib
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torch_lsoc"
# The library's public namespaces: entry points, benches and configs name nothing deeper.
PUBLIC = ("torch_lsoc", "torch_lsoc.discrete", "torch_lsoc.continuous", "torch_lsoc.continuous.learned", "torch_lsoc.models",
          "torch_lsoc.studies")
# Beyond the standard library, the library itself needs torch, tqdm for the progress of long work,
# and numpy for its faster CPU exp and log kernels (torch_lsoc/_cpu_kernels.py).
LIBRARY_DEPENDENCIES = {"torch", "tqdm", "numpy", "torch_lsoc"}


def imported_modules(path: Path) -> list[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                out.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module != "__future__":
                out.append(node.module)
    return out


def library_files() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", library_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_library_imports_the_standard_library_torch_tqdm_and_numpy_only(path):
    allowed = LIBRARY_DEPENDENCIES | set(sys.stdlib_module_names)
    assert [m for m in imported_modules(path) if m.split(".")[0] not in allowed] == []


@pytest.mark.parametrize(("half", "other"), [("discrete", "continuous"), ("continuous", "discrete")])
def test_the_two_time_settings_do_not_import_each_other(half, other):
    for path in sorted((PACKAGE / half).rglob("*.py")):
        assert not [m for m in imported_modules(path) if m.startswith(f"torch_lsoc.{other}")], path


CORE = ("_graph.py", "_compose.py", "_atomic.py", "_safe_load.py", "discrete", "continuous")


def core_files() -> list[Path]:
    return sorted(p for name in CORE for p in ([PACKAGE / name] if name.endswith(".py") else (PACKAGE / name).rglob("*.py")))


@pytest.mark.parametrize("path", core_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_core_knows_no_model_or_study(path):
    assert [m for m in imported_modules(path) if m.startswith(("torch_lsoc.models", "torch_lsoc.studies"))] == []


@pytest.mark.parametrize("path", sorted((PACKAGE / "models").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_models_know_no_study(path):
    assert [m for m in imported_modules(path) if m.startswith("torch_lsoc.studies")] == []


def test_the_core_defines_no_model():
    names = {name for half in ("discrete", "continuous") for name in importlib.import_module(f"torch_lsoc.{half}").__all__}
    assert names.isdisjoint(importlib.import_module("torch_lsoc.models").__all__)


def test_every_module_is_private_behind_its_packages_init():
    public = [str(p.relative_to(ROOT)) for p in library_files() if p.name != "__init__.py" and not p.name.startswith("_")]
    assert public == []


def script_files() -> list[Path]:
    return sorted([*(ROOT / "train").rglob("*.py"), *(ROOT / "bench").rglob("*.py")])


@pytest.mark.parametrize("path", script_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_entry_points_and_benches_import_public_names_only(path):
    private = [m for m in imported_modules(path) if m.startswith("torch_lsoc") and m not in PUBLIC]
    assert private == []


def test_configs_build_public_names_only():
    targets = sorted({m for path in (ROOT / "configs").rglob("*.yaml")
                      for m in re.findall(r"_target_:\s*(torch_lsoc[\w.]*)", path.read_text())})
    assert targets
    for target in targets:
        namespace, _, name = target.rpartition(".")
        assert namespace in PUBLIC, target
        assert name in importlib.import_module(namespace).__all__, target


def test_every_module_has_its_mirror_test_file():
    """``torch_lsoc/a/_b.py`` is tested in ``tests/a/test_b.py``."""
    modules = [p for p in library_files() if p.name != "__init__.py"]
    mirrors = {p: ROOT / "tests" / p.parent.relative_to(PACKAGE) / f"test_{p.stem.lstrip('_')}.py" for p in modules}
    assert [str(p.relative_to(ROOT)) for p, test in mirrors.items() if not test.exists()] == []
