"""Imports run one way: numerics -> model -> estimators -> calibrator ->
io / viz / cli, and neither estimator imports the other. Read from the
sources (relative and absolute imports, those inside functions too)."""

import re
from pathlib import Path

import pytest

import onlinecal

ROOT = Path(onlinecal.__file__).resolve().parent

#: each module's layer, by its path below onlinecal/ (first match wins)
LAYERS = [
    ("errors.py", 0), ("numerics/", 0),
    ("model/", 1),
    ("estimators/", 2),
    ("calibrator.py", 3), ("estimate.py", 3), ("checkpoint.py", 3),
    ("io/", 4), ("viz/", 4), ("cli.py", 4), ("__init__.py", 4),
]

IMPORT = re.compile(r"^[ \t]*from[ \t]+(\.+|onlinecal\b)([\w.]*)[ \t]+import[ \t]+"
                    r"(\([^)]*\)|[^\n]*)|^[ \t]*import[ \t]+(onlinecal[\w.]*)", re.M)


def _layer(rel: str) -> int:
    return next(level for prefix, level in LAYERS if rel == prefix or rel.startswith(prefix))


def _targets(path: Path):
    """(relative path of each package module that ``path`` imports)."""
    package = path.parent.relative_to(ROOT.parent).parts
    for dots, module, names, plain in IMPORT.findall(path.read_text()):
        if plain:
            parts = plain.split(".")
        elif dots.startswith("."):
            parts = list(package[:len(package) - len(dots) + 1])
            parts += [m for m in module.split(".") if m]
        else:
            parts = ["onlinecal"] + [m for m in module.split(".") if m]
        candidates = [parts] + [parts + [n] for n in re.split(r"[\s,()]+", names.split("#")[0])
                                if n.isidentifier()]
        for c in candidates:
            target = ROOT.parent.joinpath(*c)
            for f in (target.with_suffix(".py"), target / "__init__.py"):
                if f.is_file() and f != path:
                    yield f.relative_to(ROOT).as_posix()


MODULES = sorted(p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*.py"))


@pytest.mark.parametrize("module", MODULES)
def test_no_module_imports_upward(module):
    level = _layer(module)
    up = [t for t in _targets(ROOT / module) if _layer(t) > level and t != "__init__.py"]
    assert not up, f"{module} (layer {level}) imports {up}"


@pytest.mark.parametrize("one,other", [("full", "two_stage"), ("two_stage", "full")])
def test_the_estimators_do_not_import_each_other(one, other):
    for p in (ROOT / "estimators" / one).rglob("*.py"):
        assert not [t for t in _targets(p) if t.startswith(f"estimators/{other}/")], p


def test_the_top_level_holds_entry_points_and_folders():
    modules = {p.name for p in ROOT.glob("*.py")}
    folders = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert folders == {"numerics", "model", "estimators", "io", "viz"}
    assert modules == {"__init__.py", "calibrator.py", "checkpoint.py", "cli.py", "errors.py",
                       "estimate.py"}
