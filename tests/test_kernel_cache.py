"""onlinecal.numerics.kernel_cache: a cached kernel is stamped with its module's
sources and its dependencies', so an edit invalidates exactly the kernels
that can see it; the compile announcement is printed once."""

from pathlib import Path

import pytest

import onlinecal
from onlinecal.numerics import kernel_cache
from onlinecal.numerics.rotations import exp_vector


def _package(tmp_path: Path) -> Path:
    """pkg/: a imports b (relatively, in parentheses), b imports c by the
    package's name, d imports nothing of the package."""
    root = tmp_path / "pkg"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "sub" / "__init__.py").write_text("")
    (root / "sub" / "a.py").write_text(
        "import os\nfrom ..b import (\n    f,  # the one\n    g,\n)\n")
    (root / "b.py").write_text("from pkg.c import h\n")
    (root / "c.py").write_text("h = 1\n")
    (root / "d.py").write_text("import numpy as np\n")
    return root


def test_dependencies_follow_relative_and_absolute_imports(tmp_path):
    root = _package(tmp_path)
    deps = {p.relative_to(root).as_posix()
            for p in kernel_cache.dependencies(root / "sub/a.py", root)}
    assert deps == {"sub/a.py", "b.py", "c.py"}
    assert kernel_cache.dependencies(root / "d.py", root) == (root / "d.py",)


def test_an_edit_changes_the_stamp_of_exactly_the_modules_that_import_it(tmp_path):
    root = _package(tmp_path)
    before = {m: kernel_cache.source_stamp(root / m, root) for m in ("sub/a.py", "b.py", "d.py")}
    (root / "c.py").write_text("h = 2  # an edit of a dependency only\n")
    after = {m: kernel_cache.source_stamp(root / m, root) for m in before}
    assert after["sub/a.py"] != before["sub/a.py"] and after["b.py"] != before["b.py"]
    assert after["d.py"] == before["d.py"]


def test_the_package_kernels_carry_the_dependency_stamp():
    """A kernel module's cache is indexed by the stamp over its imports,
    not numba's own stamp of one file."""
    index = exp_vector._cache._cache_file
    source = Path(onlinecal.numerics.rotations.__file__)
    assert index._source_stamp == kernel_cache.source_stamp(source)
    first = next(loc for cls in kernel_cache._LOCATORS
                 if (loc := cls.from_function(exp_vector.py_func, str(source))) is not None)
    assert exp_vector._cache.cache_path == first.get_cache_path()


def test_the_cache_folder_is_writable():
    d = kernel_cache.cache_dir()
    assert d.is_dir()
    probe = d / "onlinecal-write-probe"
    probe.write_text("x")
    probe.unlink()


def test_the_compile_is_announced_once(tmp_path, monkeypatch, capsys):
    marker = tmp_path / "marker"
    monkeypatch.setattr(kernel_cache, "_marker", lambda what: marker)
    with kernel_cache.announce_compile("test estimator", "a moment"):
        pass
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "compiling the test estimator" in err and "a moment" in err
    with kernel_cache.announce_compile("test estimator", "a moment"):
        pass
    assert capsys.readouterr().err == ""


def test_without_a_writable_folder_it_still_runs_and_says_so(monkeypatch, capsys):
    def no_folder(what):
        raise OSError("read-only")
    monkeypatch.setattr(kernel_cache, "_marker", no_folder)
    with kernel_cache.announce_compile("test estimator", "a moment"):
        ran = True
    assert ran and "memory only" in capsys.readouterr().err


@pytest.mark.parametrize("outside", ["/usr/lib/python3/dist-packages/x.py", __file__])
def test_only_the_package_kernels_use_these_locators(outside):
    for cls in kernel_cache._LOCATORS:
        assert cls.from_function(test_the_cache_folder_is_writable, outside) is None


def test_cache_files_are_named_by_the_stamp():
    """Each version of the sources has its own cache files: numba never
    reads (unpickles) another version's index."""
    stamp = kernel_cache.source_stamp(Path(onlinecal.numerics.rotations.__file__))
    assert stamp[:16] in exp_vector._cache._cache_file._index_name


def test_other_versions_files_are_pruned(tmp_path):
    current, old = "0123456789abcdef", "fedcba9876543210"
    keep = [f"rot.exp-10-{current}.py311.nbi", f"rot.exp-10-{current}.py311.1.nbc",
            f"other.f-3-{old}.py311.nbi", "rot.py", "onlinecal-compiled-x"]
    drop = [f"rot.exp-12-{old}.py311.nbi", f"rot.exp-12-{old}.py311.1.nbc",
            "rot.exp-10.py311.nbi"]                   # numba's own naming: no stamp
    for name in keep + drop:
        (tmp_path / name).write_bytes(b"not a pickle")
    assert kernel_cache._prune(tmp_path, "rot", current) == len(drop)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep)


def test_a_read_only_installation_caches_in_the_user_folder(monkeypatch):
    """Where the package's __pycache__ cannot be written (a read-only
    site-packages), the kernels go to numba's per-user cache folder, and
    cache_dir() says so."""
    def read_only(self):
        raise PermissionError("read-only")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(kernel_cache.numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(kernel_cache._InTree, "ensure_cache_path", read_only)
    where = kernel_cache.cache_dir()
    assert kernel_cache._ROOT not in where.parents
    assert where.is_dir()
