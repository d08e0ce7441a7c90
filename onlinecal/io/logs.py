"""Recorded logs (docs/formats.md): a directory with ``setup.toml``,
``samples.npz`` and, for simulated logs, ``truth.toml``.

``samples.npz`` holds ``t`` (N,), ``q`` (N, n), and for a ``[stereo]``
setup ``uv_left`` and ``uv_right`` (N, P, 2), for a ``[[camera]]`` setup
``pixels`` (N, C, P, 2), ``qdot`` (N, n) and optionally ``qddot`` (N, n),
the joint stream they come from, ``joint_t`` (M,) and ``joint_q`` (M, n),
``pixel_scale`` (N, C, P), each corner's noise relative to the
cameras' ``pixel_sigma`` (absent: 1 for all), and ``images_skipped`` (N,
C), 1 where ``onlinecal track`` skipped a camera's image as unreadable
(absent: none), float64, NaN where a point was not seen; a device log (``[measurement]
kind = "pose"`` or ``"position"``) holds ``pose`` (N, 4, 4) or
``position`` (N, 3), and optionally ``cov`` (N, m, m); in place of ``q``
it may hold ``flange_pose`` (N, 4, 4), the pose of frame {n} in the base
frame per frame (the arm then exact: :mod:`onlinecal.model.flange_poses`;
``[robot]`` not needed). A simulated log of
a changing arm also holds its truth per frame, ``truth_errors`` (N, p), the
true value of each of ``truth_names`` (p,) at the frame's time (the
calibrator never reads them; :func:`read_truth_errors`). Files are written
to a temporary name and renamed, so an interrupted write leaves no
partial file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import tomllib
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..model.devices import DeviceSetup, Measurement
from ..model.flange_poses import FlangePoseArm, flange_joints
from ..model.sample import Sample
from ..model.setup import Setup, load_setup
from .joint_stream import JointStream

__all__ = ["DeviceLog", "PixelArrays", "RecordedLog", "dumps_toml", "read_log", "read_truth",
           "read_truth_errors", "write_atomic",
           "write_device_log", "write_log", "write_pixel_log"]

SAMPLE_KEYS = ("t", "q", "uv_left", "uv_right")
#: the arrays of a log of pixel cameras, and those it may hold beside them
#: (with the joint stream's ``joint_t``, ``joint_q``)
PIXEL_KEYS = ("t", "q", "qdot", "pixels")
OPTIONAL_PIXEL_KEYS = ("qddot", "pixel_scale", "images_skipped")


@dataclass(frozen=True, eq=False)
class RecordedLog:
    """A log read back: its setup and the sample arrays (``uv_left``,
    ``uv_right`` of a stereo log, else None; ``pixels``, ``qdot`` and, when
    it holds them, ``qddot``, the joint stream ``joint_t``, ``joint_q`` and
    the corners' noise scales ``pixel_scale`` and the mask
    ``images_skipped`` (N, C) of the images ``onlinecal track`` could not
    read, of a log of pixel cameras, else None)."""

    setup: Setup
    t: np.ndarray
    q: np.ndarray
    uv_left: np.ndarray | None = None
    uv_right: np.ndarray | None = None
    pixels: np.ndarray | None = None
    qdot: np.ndarray | None = None
    qddot: np.ndarray | None = None
    joint_t: np.ndarray | None = None
    joint_q: np.ndarray | None = None
    pixel_scale: np.ndarray | None = None
    images_skipped: np.ndarray | None = None

    def __len__(self) -> int:
        return self.t.shape[0]

    def samples(self, joints_at: float = 0.0) -> Iterator[Sample]:
        """The frames in order, as :class:`onlinecal.Sample`; ``joints_at``
        (s, a log with its joint stream): their joints read from the stream
        at ``t + joints_at`` (``Sample.joints_at``) instead of the log's."""
        q, qdot, qddot = self.q, self.qdot, self.qddot
        if joints_at:
            q, qdot, qddot, _ = JointStream(self.joint_t, self.joint_q).at(self.t + joints_at)
        for k in range(len(self)):
            if self.pixels is not None:
                yield Sample(float(self.t[k]), q[k], pixels=self.pixels[k], qdot=qdot[k],
                             qddot=None if qddot is None else qddot[k], joints_at=joints_at,
                             pixel_scale=None if self.pixel_scale is None
                             else self.pixel_scale[k])
            else:
                yield Sample(float(self.t[k]), self.q[k], self.uv_left[k], self.uv_right[k])


@dataclass(frozen=True, eq=False)
class DeviceLog:
    """A device log read back: its setup, ``t``, ``q``, the measurements ``z``
    ((N, 4, 4) poses or (N, 3) positions) and ``cov`` (N, m, m) or None."""

    setup: DeviceSetup
    t: np.ndarray
    q: np.ndarray
    z: np.ndarray
    cov: np.ndarray | None = None

    def __len__(self) -> int:
        return self.t.shape[0]

    def samples(self) -> Iterator[Measurement]:
        """The frames in order, as :class:`onlinecal.Measurement`."""
        for k in range(len(self)):
            yield Measurement(float(self.t[k]), self.q[k], self.z[k],
                              None if self.cov is None else self.cov[k])


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: Mapping, _prefix: str = "") -> str:
    """Serialise nested dicts of numbers, strings, bools and lists to TOML.

    Floats use ``repr`` so they read back bit-identically.
    """
    lines, tables = [], []
    for key, value in data.items():
        if isinstance(value, Mapping):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for key, value in tables:
        name = f"{_prefix}{key}"
        out += f"\n[{name}]\n" + dumps_toml(value, name + ".")
    return out


def write_atomic(path, data: bytes | str) -> None:
    """Write a file through a temporary sibling and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())           # the data on disk before the name points at it
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_log(logdir, setup: Setup, t, q, uv_left, uv_right, truth: Mapping | None = None,
              truth_errors: tuple | None = None):
    """Write a recorded log directory of a stereo setup (created if needed);
    ``truth_errors`` is ``(names, errors)`` of a changing arm (module doc)."""
    _write(logdir, setup, dict(zip(SAMPLE_KEYS, (t, q, uv_left, uv_right))), truth,
           truth_errors)


@dataclass(frozen=True, eq=False)
class PixelArrays:
    """The per-frame arrays of a log of pixel cameras, as ``samples.npz``
    names them (module doc): ``t`` (N,), ``q`` and ``qdot`` (N, n),
    ``pixels`` (N, C, P, 2), and the optional ``qddot`` (N, n), the joint
    accelerations, ``pixel_scale`` (N, C, P), the corners' noise scales,
    and ``images_skipped`` (N, C), the images that could not be read (None:
    left out of the log)."""

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    pixels: np.ndarray
    qddot: np.ndarray | None = None
    pixel_scale: np.ndarray | None = None
    images_skipped: np.ndarray | None = None

    def arrays(self) -> dict:
        """The arrays given, by their ``samples.npz`` name."""
        named = ((f.name, getattr(self, f.name)) for f in fields(self))
        return {k: v for k, v in named if v is not None}


def write_pixel_log(logdir, setup: Setup, arrays: PixelArrays, truth: Mapping | None = None,
                    joints: JointStream | None = None, truth_errors: tuple | None = None):
    """Write a recorded log directory of a setup of pixel cameras (created if
    needed) holding ``arrays``; ``joints``, the joint stream the frames'
    joints were read from, and ``truth_errors`` (as :func:`write_log`) are
    optional::

        write_pixel_log(out, setup, PixelArrays(t, q, qdot, pixels, pixel_scale=scale))
    """
    arrays = arrays.arrays()
    if joints is not None:
        arrays["joint_t"], arrays["joint_q"] = joints.t, joints.q
    _write(logdir, setup, arrays, truth, truth_errors)


def write_device_log(logdir, setup: DeviceSetup, t, q, z, cov=None,
                     truth: Mapping | None = None, truth_errors: tuple | None = None):
    """Write a device log directory (created if needed); ``truth_errors`` as
    :func:`write_log`; ``q`` the flange poses (N, 4, 4), ``flange_pose``,
    for a setup whose arm is a :class:`FlangePoseArm`."""
    joints = "flange_pose" if isinstance(setup.robot, FlangePoseArm) else "q"
    arrays = {"t": t, joints: q, setup.kind: z}
    if cov is not None:
        arrays["cov"] = cov
    _write(logdir, setup, arrays, truth, truth_errors)


def _write(logdir, setup, arrays: dict, truth: Mapping | None,
           truth_errors: tuple | None = None) -> None:
    logdir = Path(logdir)
    logdir.mkdir(parents=True, exist_ok=True)
    write_atomic(logdir / "setup.toml", dumps_toml(setup.to_dict(logdir)))
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    if truth_errors is not None:
        names, errors = truth_errors
        arrays["truth_errors"] = np.asarray(errors, dtype=np.float64)
        arrays["truth_names"] = np.asarray(names, dtype=str)
    fd, tmp = tempfile.mkstemp(dir=logdir, prefix=".samples.", suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, logdir / "samples.npz")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if truth is not None:
        write_atomic(logdir / "truth.toml", dumps_toml(truth))


def _arrays(path: Path, keys, optional=()) -> dict:
    """The named float64 arrays of ``samples.npz`` (``optional`` ones if present)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise LogError(f"{path}: missing array {missing[0]!r} (the setup.toml beside "
                               f"it needs {list(keys)}; the file holds {z.files})")
            return {k: np.asarray(z[k], dtype=np.float64) for k in (*keys, *optional)
                    if k in z.files}
    except LogError:
        raise
    except FileNotFoundError:
        raise LogError(f"{path}: file not found") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise LogError(f"{path}: unreadable or truncated ({e})") from None


def _check_shapes(path, arrays: dict, expected: dict, what: str) -> None:
    for k, shape in expected.items():
        if k in arrays and arrays[k].shape != shape:
            raise LogError(f"{path}: array {k!r} has shape {list(arrays[k].shape)}, expected "
                           f"{list(shape)} ({what} from setup.toml)")


def read_log(logdir) -> RecordedLog | DeviceLog:
    """Read and check a log directory; raises :class:`LogError` naming the file and key."""
    logdir = Path(logdir)
    if not logdir.is_dir():
        raise LogError(f"{logdir}: not a log directory (expected setup.toml and samples.npz)")
    setup = load_setup(logdir / "setup.toml")
    path = logdir / "samples.npz"
    n = setup.robot.n
    if isinstance(setup, DeviceSetup):
        return _device_log(path, setup)
    pixels = setup.rig.in_pixels
    keys = PIXEL_KEYS if pixels else SAMPLE_KEYS
    arrays = _arrays(path, keys, optional=OPTIONAL_PIXEL_KEYS + ("joint_t", "joint_q")
                     if pixels else ())
    t = arrays["t"]
    N, P = t.shape[0] if t.ndim == 1 else -1, setup.object_points.shape[0]
    images = {"pixels": (N, len(setup.rig), P, 2), "qdot": (N, n), "qddot": (N, n),
              "pixel_scale": (N, len(setup.rig), P), "images_skipped": (N, len(setup.rig))} \
        if pixels else \
        {"uv_left": (N, P, 2), "uv_right": (N, P, 2)}
    stream_t = arrays.get("joint_t", t)
    M = stream_t.shape[0] if stream_t.ndim == 1 else -1
    _check_shapes(path, arrays, {"t": (N,), "q": (N, n), "joint_q": (M, n), **images},
                  f"N samples, n = {n} joints, P = {P} points"
                  + (f", C = {len(setup.rig)} cameras" if pixels else "")
                  + (f", M = {M} joint states" if "joint_t" in arrays else ""))
    if ("joint_t" in arrays) != ("joint_q" in arrays):
        raise LogError(f"{path}: holds one of joint_t and joint_q; the joint stream needs both")
    scale = arrays.get("pixel_scale")
    if scale is not None:
        seen = np.all(np.isfinite(arrays["pixels"]), axis=-1)
        if not np.all(scale[seen] > 0):
            raise LogError(f"{path}: array 'pixel_scale' must be positive and finite wherever "
                           "'pixels' holds a corner (each corner's noise over pixel_sigma)")
    if "images_skipped" in arrays:
        arrays["images_skipped"] = arrays["images_skipped"] != 0
    return RecordedLog(setup, **arrays)


def _device_log(path: Path, setup: DeviceSetup) -> DeviceLog:
    """The arrays of a device log (:func:`read_log`): ``q``, or
    ``flange_pose`` (turned into a :class:`FlangePoseArm`'s joint vectors,
    the setup's arm made one: the arm exact) when the arm is one or the
    log holds no ``q``."""
    flange = isinstance(setup.robot, FlangePoseArm)
    if not flange:
        with np.load(path, allow_pickle=False) as z:
            flange = "q" not in z.files and "flange_pose" in z.files
    joints = "flange_pose" if flange else "q"
    arrays = _arrays(path, ("t", joints, setup.kind), optional=("cov",))
    t = arrays["t"]
    N, m = t.shape[0] if t.ndim == 1 else -1, setup.meas_dim
    z_shape = (N, 4, 4) if setup.kind == "pose" else (N, 3)
    q_shape = (N, 4, 4) if flange else (N, setup.robot.n)
    _check_shapes(path, arrays, {"t": (N,), joints: q_shape, setup.kind: z_shape,
                                 "cov": (N, m, m)},
                  f"N samples, {'flange poses' if flange else f'n = {setup.robot.n} joints'} "
                  f"and a {setup.kind} measurement")
    q = arrays[joints]
    if flange:
        q = flange_joints(q, f"{path}: array 'flange_pose'")
        # the positions' scale, for the poses' prior (the arm's reach)
        reach = max(float(np.linalg.norm(q[:, 3:], axis=1).max()) if len(q) else 0.0, 1.0)
        setup = dataclasses.replace(setup, robot=FlangePoseArm(setup.robot.mount, reach),
                                    urdf=None)
    return DeviceLog(setup, t, q, arrays[setup.kind], arrays.get("cov"))


def read_truth_errors(logdir) -> tuple[tuple, np.ndarray] | None:
    """``(truth_names, truth_errors)`` of a simulated log of a changing arm
    (None if the log has none; the calibrator never reads them)."""
    path = Path(logdir) / "samples.npz"
    with np.load(path, allow_pickle=False) as z:
        if "truth_errors" not in z.files:
            return None
        return tuple(z["truth_names"].tolist()), np.asarray(z["truth_errors"], float)


def read_truth(logdir) -> dict:
    """``truth.toml`` of a simulated log (the calibrator never reads it)."""
    path = Path(logdir) / "truth.toml"
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise LogError(f"{path}: file not found (only simulated logs have a truth)") from None
    except tomllib.TOMLDecodeError as e:
        raise LogError(f"{path}: not valid TOML ({e})") from None
