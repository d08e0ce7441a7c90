"""Imports run one way: numerics -> model -> factors -> estimators ->
calibrator -> io / viz / cli, and no estimator imports another. Read from the
sources (relative and absolute imports, those inside functions too) by
onlinecal.numerics.kernel_cache.imports."""

from pathlib import Path

import pytest

import onlinecal
from onlinecal.numerics import kernel_cache

ROOT = Path(onlinecal.__file__).resolve().parent

#: each module's layer, by its path below onlinecal/ (first match wins)
LAYERS = [
    ("errors.py", 0), ("numerics/", 0),
    ("model/", 1),
    ("factors/", 2),
    ("estimators/", 3),
    ("calibrator.py", 4), ("estimate.py", 4), ("checkpoint.py", 4),
    ("io/", 5), ("viz/", 5), ("cli.py", 5), ("__init__.py", 5),
]


def _layer(rel: str) -> int:
    return next(level for prefix, level in LAYERS if rel == prefix or rel.startswith(prefix))


def _targets(path: Path):
    """The package modules ``path`` imports, relative to onlinecal/
    (the reading that stamps the kernel cache)."""
    return [t.relative_to(ROOT).as_posix() for t in kernel_cache.imports(path) if t != path]


MODULES = sorted(p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*.py"))


@pytest.mark.parametrize("module", MODULES)
def test_no_module_imports_upward(module):
    level = _layer(module)
    up = [t for t in _targets(ROOT / module) if _layer(t) > level and t != "__init__.py"]
    assert not up, f"{module} (layer {level}) imports {up}"


@pytest.mark.parametrize("one,other", [(a, b) for a in ("full", "two_stage", "device")
                                       for b in ("full", "two_stage", "device") if a != b])
def test_the_estimators_do_not_import_each_other(one, other):
    for p in (ROOT / "estimators" / one).rglob("*.py"):
        assert not [t for t in _targets(p) if t.startswith(f"estimators/{other}/")], p


def test_the_top_level_holds_entry_points_and_folders():
    modules = {p.name for p in ROOT.glob("*.py")}
    folders = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert folders == {"numerics", "model", "factors", "estimators", "io", "viz"}
    assert modules == {"__init__.py", "calibrator.py", "checkpoint.py", "cli.py", "errors.py",
                       "estimate.py"}
