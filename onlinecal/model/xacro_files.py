"""Expanding a ``.xacro`` robot description without a ROS install.

The expansion is ROS's own ``xacro`` (its PyPI release, pure Python). Its
``$(find pkg)`` asks a ROS package index; here it is answered, for the
duration of one expansion, by :func:`package_path`: the ``[robot]
packages`` table first, then the folders around the file. xacro keeps its
state in module globals, so expansions run one at a time (a lock).
"""

from __future__ import annotations

import threading
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path

from ..errors import SetupError

__all__ = ["expand_xacro", "package_path"]

_LOCK = threading.Lock()


def _package_name(folder: Path) -> str | None:
    """The ``<name>`` of ``folder/package.xml`` (None: no readable one)."""
    try:
        return ET.parse(folder / "package.xml").getroot().findtext("name", "").strip() or None
    except (OSError, ET.ParseError):
        return None


def package_path(name: str, file: Path, packages: Mapping[str, Path]) -> Path:
    """The folder of ROS package ``name`` for a description at ``file``:
    ``packages[name]``, else the nearest folder above ``file`` whose
    ``package.xml`` names it, or that is called ``name``, or that holds a
    folder called ``name``. Raises :class:`onlinecal.SetupError`."""
    if name in packages:
        return Path(packages[name]).resolve()
    for folder in Path(file).resolve().parents:
        if folder.name == name or _package_name(folder) == name:
            return folder
        if (folder / name).is_dir():
            return folder / name
    raise SetupError(f"{file}: package {name!r} ($(find {name}) or package://{name}) is "
                     f"neither in [robot] packages nor a folder above the file; add "
                     f'packages = {{ {name} = "path/to/{name}" }} to [robot]')


@contextmanager
def _finding(file: Path, packages: Mapping[str, Path]):
    """xacro's ``$(find pkg)`` answered by :func:`package_path` inside the block."""
    from xacro import substitution_args

    saved = substitution_args._eval_find
    substitution_args._eval_find = lambda name: str(package_path(name, file, packages))
    try:
        yield
    finally:
        substitution_args._eval_find = saved


def _missing_package(e: BaseException) -> SetupError | None:
    """The :func:`package_path` error that xacro wrapped into ``e``, if any."""
    while e is not None and not isinstance(e, SetupError):
        e = getattr(e, "exc", None) or e.__cause__ or e.__context__
    return e


def expand_xacro(path, packages: Mapping[str, Path] | None = None,
                 args: Mapping[str, str] | None = None) -> str:
    """The URDF text a xacro file expands to, with ``args`` as its
    ``<xacro:arg>`` values (``name:=value`` on xacro's command line).
    Raises :class:`onlinecal.SetupError` naming the file and xacro's reason."""
    import xacro

    path = Path(path)
    if not path.is_file():
        raise SetupError(f"{path}: file not found")
    with _LOCK, _finding(path, packages or {}):
        try:
            doc = xacro.process_file(str(path.resolve()),
                                     mappings={k: str(v) for k, v in (args or {}).items()})
        except Exception as e:  # xacro raises XacroException, NameError, ExpatError, ...
            missing = _missing_package(e)
            if missing is not None:
                raise missing from None
            where = " ".join(str(f) for f in (xacro.filestack or [])[-1:] if f)
            reason = " ".join(str(e).split()) or type(e).__name__
            raise SetupError(f"{path}: the xacro does not expand ({type(e).__name__}: {reason}"
                             f"{'; in ' + where if where and where != str(path.resolve()) else ''}"
                             "); fix the xacro, or pass its arguments as [robot] xacro_args"
                             ) from None
    return doc.toprettyxml(indent="  ")
