"""Reading validated values out of parsed TOML tables.

Every reader names where the value came from (``file: [section] key``) in
its error, so a user can find and fix it; unknown keys are errors too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import transform, transform_parts
from .chain import JointChain
from .kinematics import RobotModel
from .urdf import read_urdf

__all__ = ["MDH_COLUMNS", "REQUIRED", "Table", "UrdfSource", "chain_from_setup", "pose_table",
           "read_arm", "read_chain", "read_pose", "read_robot", "read_urdf_source", "robot_table",
           "urdf_table"]

#: The modified-DH columns of a ``[robot]`` table.
MDH_COLUMNS = ("alpha", "a", "theta_offset", "d")

REQUIRED = object()


class Table:
    """A view of one TOML table that hands out checked values and remembers
    which keys were read, so :meth:`done` can reject the rest as unknown."""

    def __init__(self, data: Any, where: str, error: type[Exception]):
        self.where, self.error = where, error
        if not isinstance(data, Mapping):
            raise error(f"{where}: expected a table, got {type(data).__name__}")
        self.data, self.read = data, set()

    def fail(self, key: str, message: str):
        raise self.error(f"{self.where} {key}: {message}")

    def _get(self, key, default):
        self.read.add(key)
        if key in self.data:
            return self.data[key]
        if default is REQUIRED:
            self.fail(key, "is required but missing")
        return default

    def has(self, key: str) -> bool:
        return key in self.data

    def value(self, key: str, default=REQUIRED):
        """The raw value of ``key`` (``default`` when absent), marked read:
        for a reader of its own (a word or a number, a list of names)."""
        return self._get(key, default)

    def sub(self, key: str, required: bool = False) -> Table:
        value = self._get(key, REQUIRED if required else {})
        section = self.where.rstrip("]") + f".{key}]" if self.where.endswith("]") else \
            f"{self.where} [{key}]"
        return Table(value, section, self.error)

    def tables(self, key: str) -> list[Table]:
        """The array of tables ``[[key]]`` (absent: empty), each a :class:`Table`."""
        items = self._get(key, [])
        if not isinstance(items, list):
            self.fail(key, f"expected an array of tables ([[{key}]]), got {items!r}")
        head, _, inner = self.where.rpartition("[")
        name = f"{head}[[{inner.rstrip(']')}.{key}" if self.where.endswith("]") else \
            f"{self.where} [[{key}"
        return [Table(item, f"{name}]] #{k + 1}", self.error) for k, item in enumerate(items)]

    def string(self, key, default=REQUIRED, choices=None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            self.fail(key, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(key, f"{v!r} is not one of {list(choices)}")
        return v

    def boolean(self, key, default=REQUIRED) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {v!r}")
        return v

    def integer(self, key, default=REQUIRED, minimum=None) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            self.fail(key, f"must be >= {minimum}, got {v}")
        return v

    def number(self, key, default=REQUIRED, positive=False, nonnegative=False) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(key, f"expected a number, got {v!r}")
        try:
            v = float(v)
        except OverflowError:
            self.fail(key, f"must be finite, got {v!r}")
        if not math.isfinite(v):
            self.fail(key, f"must be finite, got {v}")
        if positive and v <= 0:
            self.fail(key, f"must be positive, got {v}")
        if nonnegative and v < 0:
            self.fail(key, f"must not be negative, got {v}")
        return v

    def array(self, key, default=REQUIRED, shape=None) -> np.ndarray:
        """A finite float array; ``shape`` may hold None for a free axis."""
        v = self._get(key, default)
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError, OverflowError):
            self.fail(key, f"expected a list of numbers, got {v!r}")
        if arr.dtype == object or not np.all(np.isfinite(arr)):
            self.fail(key, f"expected finite numbers, got {v!r}")
        if shape is not None and (arr.ndim != len(shape) or any(
                s is not None and s != n for s, n in zip(shape, arr.shape))):
            want = "x".join("N" if s is None else str(s) for s in shape)
            self.fail(key, f"expected shape {want}, got {list(arr.shape)}")
        return arr

    def done(self):
        """Reject every key that no reader asked for."""
        unknown = sorted(set(self.data) - self.read, key=str)
        if unknown:
            self.fail(unknown[0], f"unknown key (known here: {sorted(self.read)})")


def pose_table(T) -> dict:
    """The ``{translation, quaternion}`` table of a (4, 4) pose."""
    t, q = transform_parts(T)
    return {"translation": t.tolist(), "quaternion": q.tolist()}


def read_pose(t: Table) -> np.ndarray:
    """A (4, 4) pose from a ``{translation, quaternion [x, y, z, w]}`` table."""
    T = transform(t.array("translation", shape=(3,)), t.array("quaternion", shape=(4,)),
                  field=t.where)
    t.done()
    return T


def read_robot(r: Table, mount_required: bool = True, then=None) -> RobotModel:
    """The arm of a ``[robot]`` table: its modified-DH columns and ``mount``
    (identity when absent and not required), followed by ``then``. The
    caller reads the table's other keys, then calls ``r.done()``."""
    cols = {k: r.array(k, shape=(None,)) for k in MDH_COLUMNS}
    return RobotModel.from_mdh(mount=_mount(r, mount_required, then), **cols)


def _mount(r: Table, required: bool, then) -> np.ndarray:
    """``[robot.mount]`` (identity when absent and not required), then ``then``."""
    mount = read_pose(r.sub("mount", required=True)) if required or r.has("mount") \
        else np.eye(4)
    return mount if then is None else mount @ then


def _names_to_text(r: Table, key: str) -> dict[str, str]:
    """A ``{name = "text"}`` table (numbers and booleans as xacro spells them)."""
    table = r.value(key, {})
    if not isinstance(table, Mapping) or not all(
            isinstance(v, (str, int, float)) for v in table.values()):
        r.fail(key, f'expected a table of names to strings, like {{ name = "value" }}, '
                    f"got {table!r}")
    return {str(k): (str(v).lower() if isinstance(v, bool) else str(v))
            for k, v in table.items()}


class UrdfSource(NamedTuple):
    """Where a URDF ``[robot]`` table's chain comes from: the file (resolved
    against the setup's folder), its links, packages and xacro arguments;
    ``urdf_text(path, packages, xacro_args)`` is the text the chain is read
    from, which a calibrated URDF is written from."""

    path: Path
    base_link: str
    tip_link: str
    packages: dict
    xacro_args: dict


def read_urdf_source(r: Table, base: Path | None = None) -> UrdfSource:
    """The ``urdf``, ``base_link``, ``tip_link``, ``packages`` (``{name =
    "folder"}`` for ``package://`` and ``$(find)``) and ``xacro_args`` keys of
    a ``[robot]`` table; file and folders are relative to ``base``, the
    setup's folder. The modified-DH columns beside them are an error."""
    both = [k for k in MDH_COLUMNS if r.has(k)]
    if both:
        r.fail(both[0], "give either urdf (with base_link and tip_link) or the modified-DH "
                        "columns alpha, a, theta_offset, d, not both")
    folder = Path(".") if base is None else Path(base)
    return UrdfSource(folder / r.string("urdf"), r.string("base_link"), r.string("tip_link"),
                      {k: folder / v for k, v in _names_to_text(r, "packages").items()},
                      _names_to_text(r, "xacro_args"))


def read_chain(r: Table, base: Path | None = None, mount_required: bool = True,
               then=None) -> JointChain:
    """The arm of a URDF ``[robot]`` table (:func:`read_urdf_source`) with
    its ``mount`` (the rig in the tip link) as for :func:`read_robot`. The
    caller calls ``r.done()``."""
    source = read_urdf_source(r, base)
    mount = _mount(r, mount_required, then)
    try:
        return read_urdf(source.path, source.base_link, source.tip_link,
                         packages=source.packages, xacro_args=source.xacro_args, mount=mount)
    except SetupError as e:
        raise SetupError(f"{r.where} urdf: {e}") from None


def read_arm(r: Table, base: Path | None = None, mount_required: bool = True,
             then=None) -> tuple[RobotModel | JointChain, UrdfSource | None]:
    """The arm of a ``[robot]`` table, written either way: ``(chain, its
    source)`` for a ``urdf`` (:func:`read_chain`), ``(model, None)`` for the
    modified-DH columns (:func:`read_robot`). The caller calls ``r.done()``."""
    if r.has("urdf"):
        return read_chain(r, base, mount_required, then), read_urdf_source(r, base)
    return read_robot(r, mount_required, then), None


def urdf_table(source: UrdfSource, mount, folder: Path | None = None) -> dict:
    """The ``[robot]`` table of a URDF arm (inverse of :func:`read_arm`): the
    file and package folders relative to ``folder`` (the setup's) where they
    lie inside it, else absolute."""
    def where(path) -> str:
        path = Path(path).resolve()
        if folder is not None and path.is_relative_to(Path(folder).resolve()):
            return path.relative_to(Path(folder).resolve()).as_posix()
        return str(path)

    table = {"urdf": where(source.path), "base_link": source.base_link,
             "tip_link": source.tip_link, "mount": pose_table(mount)}
    if source.packages:
        table["packages"] = {k: where(v) for k, v in source.packages.items()}
    if source.xacro_args:
        table["xacro_args"] = dict(source.xacro_args)
    return table


def chain_from_setup(data, where: str = "setup", base: Path | None = None) -> JointChain:
    """The :class:`JointChain` of a parsed ``setup.toml`` whose ``[robot]``
    names a ``urdf`` (:func:`read_chain`; the mount optional). Only the
    chain's keys are read: the rest of the setup is the caller's."""
    r = Table(data, where, SetupError).sub("robot", required=True)
    return read_chain(r, base, mount_required=False)


def robot_table(r: RobotModel) -> dict:
    """The ``[robot]`` table of a model."""
    return {"alpha": r.alpha.tolist(), "a": r.a.tolist(),
            "theta_offset": r.theta_offset.tolist(), "d": r.d.tolist(),
            "mount": pose_table(r.mount)}
