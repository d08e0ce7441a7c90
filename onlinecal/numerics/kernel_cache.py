"""numba's on-disk kernel cache for this package: valid per module, writable
anywhere, and announced when a first run compiles.

numba keys a cached kernel (``@njit(cache=True)``) on the content of its own
source file. A kernel that calls kernels of other modules carries compiled
copies of them, so an edit of one of those modules alone would leave it
running the old arithmetic. The locators here stamp a kernel with the
content of its module *and* of every package module that module imports,
directly or not: an edit recompiles exactly the kernels that can see it, and
the rest of the cache stays valid. They cache in the package's
``__pycache__`` folders when those are writable, otherwise in numba's
per-user cache folder (a read-only installation, a container), and
:func:`cache_dir` says which.

:func:`announce_compile` prints one line on stderr before an estimator's
kernels are compiled for the first time with these sources, this numba and
this processor, so that a first run does not look hung.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import re
import sys
from contextlib import contextmanager
from pathlib import Path

import numba
from llvmlite import binding as llvm
from numba.core import caching

__all__ = ["announce_compile", "cache_dir", "dependencies", "imports", "load_kernels",
           "loads_kernels", "source_stamp"]

_ROOT = Path(__file__).resolve().parents[1]          # the onlinecal package


def _key(path: Path) -> tuple:
    """What identifies a version of a file for the memoised readers below:
    an edit while the process runs is read again."""
    st = path.stat()
    return path, st.st_mtime_ns, st.st_size


@functools.cache
def _digest(key: tuple) -> bytes:
    return hashlib.sha256(key[0].read_bytes()).digest()


def imports(path: Path, root: Path = _ROOT) -> tuple[Path, ...]:
    """The modules of the package at ``root`` that ``path`` imports, directly
    (relatively or by the package's name, at module level or in a function)."""
    return _parsed_imports(_key(Path(path).resolve()), root)


#: ``from .x import a, b`` / ``from onlinecal.x import (a, b)`` / ``import onlinecal.x``
_IMPORT = re.compile(r"^[ \t]*(?:from[ \t]+(\.+|{pkg}\b)([\w.]*)[ \t]+import[ \t]+"
                     r"(\([^)]*\)|[^\n]*)|import[ \t]+({pkg}[\w.]*))", re.MULTILINE)


@functools.cache
def _import_pattern(package: str) -> re.Pattern:
    return re.compile(_IMPORT.pattern.format(pkg=re.escape(package)), re.MULTILINE)


@functools.cache
def _parsed_imports(key: tuple, root: Path) -> tuple[Path, ...]:
    """:func:`imports` of one version of a file (``key``: :func:`_key`)."""
    path = key[0]
    package = path.parent.relative_to(root.parent).parts
    names = []
    for dots, module, imported, plain in _import_pattern(root.name).findall(
            path.read_text(encoding="utf-8")):
        if plain:
            names.append(plain.split("."))
            continue
        base = list(package[:len(package) - len(dots) + 1]) if dots.startswith(".") else [dots]
        base += [m for m in module.strip(".").split(".") if m]
        names.append(base)
        for name in re.split(r"[\s,()]+", imported.split("#")[0]):
            if name.isidentifier():
                names.append(base + [name])
    found = set()
    for parts in names:
        target = root.parent.joinpath(*parts)
        for candidate in (target.with_suffix(".py"), target / "__init__.py"):
            if candidate.is_file():
                found.add(candidate)
    return tuple(sorted(found))


def dependencies(path: Path, root: Path = _ROOT) -> tuple[Path, ...]:
    """``path`` and every module of the package at ``root`` that it imports,
    directly or not."""
    seen, todo = set(), [Path(path).resolve()]
    while todo:
        p = todo.pop()
        if p not in seen:
            seen.add(p)
            todo.extend(imports(p, root))
    return tuple(sorted(seen))


def source_stamp(path: Path, root: Path = _ROOT) -> str:
    """A digest of the content of ``path`` and of its :func:`dependencies`."""
    h = hashlib.sha256()
    for p in dependencies(path, root):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(_digest(_key(p)))
    return h.hexdigest()


def _in_package(py_file) -> bool:
    try:
        Path(py_file).resolve().relative_to(_ROOT)
    except (OSError, ValueError):
        return False
    return True


#: characters of the stamp in a cache file's name
_STAMP_IN_NAME = 16


class _DependencyStamp:
    """Locator mixin: the source stamp covers the module's dependencies, and
    only this package's kernels are located this way.

    The stamp is also part of the cache files' names, so a version of the
    sources never reads another version's index (numba unpickles an index
    before it compares stamps: an index naming a class that no longer
    exists would raise instead of recompiling). The files of other versions
    of the same module are removed when the module's first kernel is
    located (:func:`_prune`)."""

    def get_source_stamp(self):
        return source_stamp(Path(self._py_file))

    def get_disambiguator(self):
        return f"{super().get_disambiguator()}-{self.get_source_stamp()[:_STAMP_IN_NAME]}"

    @classmethod
    def from_function(cls, py_func, py_file):
        if not _in_package(py_file):
            return None
        locator = super().from_function(py_func, py_file)
        if locator is not None:
            _prune(Path(locator.get_cache_path()), Path(py_file).stem,
                   locator.get_source_stamp()[:_STAMP_IN_NAME])
        return locator


_STAMPED = re.compile(rf"-[0-9]+-(?P<stamp>[0-9a-f]{{{_STAMP_IN_NAME}}})\.py\d+")


@functools.cache
def _prune(folder: Path, module: str, stamp: str) -> int:
    """Remove the cache files in ``folder`` of ``module``'s kernels made from
    other versions of its sources (or named without a stamp, by numba's own
    locators); how many (once per folder, module and version in a process)."""
    removed = 0
    for f in folder.glob(f"{module}.*"):
        m = _STAMPED.search(f.name)
        if f.suffix in (".nbi", ".nbc") and (m is None or m["stamp"] != stamp):
            try:
                f.unlink()
                removed += 1
            except OSError:
                pass
    return removed


class _InTree(_DependencyStamp, caching.InTreeCacheLocator):
    pass


class _UserWide(_DependencyStamp, caching.UserWideCacheLocator):
    pass


class _UserProvided(_DependencyStamp, caching.UserProvidedCacheLocator):
    pass


_LOCATORS = (_UserProvided, _InTree, _UserWide)


def _register() -> None:
    """Put the locators first in numba's list (before any kernel of the
    package is decorated: ``import onlinecal`` does it first)."""
    classes = caching.CacheImpl._locator_classes
    if classes[:len(_LOCATORS)] != list(_LOCATORS):
        classes[:0] = _LOCATORS


_register()


def cache_dir() -> Path:
    """Where the package's kernels are cached (the first locator that can
    write there: ``NUMBA_CACHE_DIR`` if set, the package's ``__pycache__``,
    else numba's per-user cache)."""
    here = _ROOT / "__init__.py"
    for cls in _LOCATORS:
        loc = cls.from_function(_register, str(here))
        if loc is not None:
            return Path(loc.get_cache_path())
    raise OSError("no writable cache directory for numba's kernels")


@functools.cache
def _marker(what: str) -> Path:
    """The file whose presence says ``what`` was compiled for these sources,
    this numba, this Python and this processor."""
    h = hashlib.sha256()
    for p in sorted(_ROOT.rglob("*.py")):
        h.update(_digest(_key(p)))
    h.update("|".join((numba.__version__, sys.version, platform.machine(),
                       llvm.get_host_cpu_name())).encode())
    return cache_dir() / f"onlinecal-compiled-{what.replace(' ', '-')}-{h.hexdigest()[:16]}"


@contextmanager
def announce_compile(what: str, roughly: str):
    """Run the block that loads (or compiles) the kernels of ``what``; if
    they have not been compiled with these sources, this numba and this
    processor before, say so first on stderr in one line, ``roughly`` being
    how long it takes. Afterwards the kernels are in the cache and later runs
    are silent."""
    try:
        marker = _marker(what)
    except OSError:
        marker = None
    if marker is None or not marker.exists():
        if marker is None:
            where = "memory only (no writable folder)"
        elif marker.parent == _ROOT / "__pycache__":
            where = f"the __pycache__ folders under {_ROOT}"
        else:
            where = marker.parent
        print(f"onlinecal: compiling the {what}'s kernels, once for this installation "
              f"({roughly} on 2 cores; cached in {where})", file=sys.stderr, flush=True)
    yield
    if marker is not None:
        try:
            marker.touch()
        except OSError:
            pass


#: module name -> the function that loads its kernels (:func:`loads_kernels`)
_WARM_UPS: dict = {}


def loads_kernels(fn):
    """Register ``fn`` (no arguments) as the function that loads, or
    compiles, every kernel of its module with the argument types of real
    calls (a decorator; one per module)."""
    _WARM_UPS[fn.__module__] = fn
    return fn


def load_kernels(*modules) -> None:
    """Load the kernels of each of ``modules`` now (their registered
    :func:`loads_kernels`), not in a control loop's step that first calls
    them."""
    for m in modules:
        _WARM_UPS[m.__name__]()
