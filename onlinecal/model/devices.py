"""Measuring devices other than the cameras: a pose (a camera on the flange
seeing a fixed board, say) or a position (a laser tracker's reflector, a
motion-capture marker) per frame (docs/formats.md "Other measuring devices").

The frames and the residuals are those of the device's factor
(:class:`onlinecal.factors.device.DeviceFactor`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SetupError
from .chain import JointChain
from .flange_poses import FlangePoseArm
from .kinematics import RobotModel
from .parameters import ParameterSet
from .tables import Table, UrdfSource, pose_table, read_arm, read_pose, robot_table, urdf_table

__all__ = ["AUTO", "KINDS", "SENSORS", "DeviceSetup", "Measurement"]

KINDS = ("pose", "position")
SENSORS = ("flange", "world")
#: a noise to estimate from the data (``sigma_position = "auto"``)
AUTO = None


@dataclass(frozen=True, eq=False)
class Measurement:
    """One frame of a device: ``Measurement(t, q, z, cov)``.

    t : float, seconds. q : (n,) joint angles, radians. z : (4, 4) target
    pose in the sensor frame (``pose``) or (3,) target point in it
    (``position``). cov : the residual's covariance for this frame ((6, 6)
    rotation first, or (3, 3)), or None: the setup's sigmas.
    """

    t: float
    q: np.ndarray
    z: np.ndarray
    cov: np.ndarray | None = None


def _noise(t: Table, key: str) -> float | None:
    """A positive sigma, or AUTO for "auto" (also when absent: unknown)."""
    if t.value(key, "auto") == "auto":
        return AUTO
    return t.number(key, positive=True)


@dataclass(frozen=True, eq=False)
class DeviceSetup:
    """The nominal world of a device log: the arm, what is measured and the
    nominal flange and world poses.

    ``robot.mount`` is ``X``, the nominal pose on the flange in frame {n}
    (the setup's ``[robot.mount]``, identity by default, followed by
    ``[measurement.on_flange]``); ``in_world`` is ``W``. ``sigma_position``
    (length unit, per coordinate) and ``sigma_rotation`` (rad, per axis)
    are None when estimated from the data ("auto"). ``robot`` is a
    :class:`.flange_poses.FlangePoseArm` (the arm exact, its flange poses
    given) when the setup has no ``[robot]``. ``camera``: the name of the
    camera the sensor is (``[measurement] camera``, a board's pose log of
    ``onlinecal track``), which names its pose in ``result.json``
    ``"poses"``; None for another device. ``pixel_sigma``: that camera's
    corner noise as ``onlinecal track`` estimated it (``[measurement]
    estimated_pixel_sigma``, its setup's ``pixel_sigma = "auto"``: the
    frames' ``cov`` are of it), reported in ``result.json`` ``"noise"``;
    None when stated or not a camera.
    """

    robot: RobotModel | JointChain | FlangePoseArm
    kind: str
    sensor: str
    in_world: np.ndarray
    sigma_position: float | None
    sigma_rotation: float | None
    sample_interval: float = 1.0
    #: where a URDF arm was read from (``[robot] urdf``), None for a modified-DH table
    urdf: UrdfSource | None = None
    camera: str | None = None
    pixel_sigma: float | None = None

    @property
    def meas_dim(self) -> int:
        return 6 if self.kind == "pose" else 3

    @classmethod
    def from_dict(cls, data, where: str = "setup", base: Path | None = None) -> DeviceSetup:
        """Build from a parsed ``setup.toml`` with a device ``[measurement]``;
        ``base`` the folder a ``[robot] urdf`` is relative to (None: the
        working directory)."""
        top = Table(data, where, SetupError)
        m = top.sub("measurement", required=True)
        kind = m.string("kind", choices=KINDS)
        sensor = m.string("sensor", "flange", choices=SENSORS)
        sp = _noise(m, "sigma_position")
        sr = _noise(m, "sigma_rotation") if kind == "pose" else None
        on_flange = read_pose(m.sub("on_flange")) if m.has("on_flange") else np.eye(4)
        in_world = read_pose(m.sub("in_world")) if m.has("in_world") else np.eye(4)
        camera = m.string("camera") if m.has("camera") else None
        pixel = m.number("estimated_pixel_sigma", positive=True) \
            if m.has("estimated_pixel_sigma") else None
        m.done()
        interval = 1.0
        if top.has("motion"):
            mo = top.sub("motion")
            interval = mo.number("sample_interval", 1.0, positive=True)
            mo.done()
        if top.has("robot"):
            r = top.sub("robot")
            robot, source = read_arm(r, base, mount_required=False, then=on_flange)
            r.done()
        else:                       # the log gives the flange poses
            robot, source = FlangePoseArm(on_flange), None
        top.done()
        in_world.setflags(write=False)
        return cls(robot, kind, sensor, in_world, sp, sr, interval, source, camera, pixel)

    def to_dict(self, folder: Path | None = None) -> dict:
        """The ``setup.toml`` tables (inverse of :meth:`from_dict`); a URDF's
        path relative to ``folder``, the setup's, where it lies inside it."""
        if isinstance(self.robot, FlangePoseArm):
            robot, on_flange = None, pose_table(self.robot.mount)
        else:
            robot = robot_table(self.robot) if self.urdf is None else \
                urdf_table(self.urdf, self.robot.mount, folder)
            on_flange = robot.pop("mount")
        m = {"kind": self.kind, "sensor": self.sensor,
             "sigma_position": "auto" if self.sigma_position is None else self.sigma_position}
        if self.kind == "pose":
            m["sigma_rotation"] = "auto" if self.sigma_rotation is None else self.sigma_rotation
        if self.camera is not None:
            m["camera"] = self.camera
        if self.pixel_sigma is not None:
            m["estimated_pixel_sigma"] = self.pixel_sigma
        m["on_flange"] = on_flange
        m["in_world"] = pose_table(self.in_world)
        return {**({} if robot is None else {"robot": robot}), "measurement": m,
                "motion": {"sample_interval": self.sample_interval}}

    def record(self) -> dict:
        """The setup's exact contents (arrays as given; a checkpoint's record)."""
        return {"robot": self.robot.record(), "measurement": {
            "kind": self.kind, "sensor": self.sensor, "in_world": self.in_world,
            "sigma_position": self.sigma_position, "sigma_rotation": self.sigma_rotation,
            "sample_interval": self.sample_interval}}

    def parameters(self) -> ParameterSet:
        """Link errors, the flange pose's six and the world pose's six."""
        return ParameterSet(self.robot, mount=True, world=True)
