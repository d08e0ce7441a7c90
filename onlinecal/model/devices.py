"""Measuring devices other than the cameras: a pose (a camera on the flange
seeing a fixed board, say) or a position (a laser tracker's reflector, a
motion-capture marker) per frame (docs/formats.md "Other measuring devices").

Frames: ``A`` is the sensor's pose and ``B`` the target's, both in the base
frame. With the sensor on the flange (``sensor = "flange"``) ``A = T_n(q) X``
and ``B = W``; with the sensor fixed in the world (``sensor = "world"``)
``A = W`` and ``B = T_n(q) X``. ``T_n(q)`` is frame {n} of the arm,
``X = A_{n+1}`` the pose on the flange (the robot's ``mount``, which the
setup's ``[measurement.on_flange]`` sets) and ``W`` the pose in the world.
A pose measurement is ``Z = A^-1 B`` (the target's pose in the sensor
frame); a position measurement is Z's translation only.

Residuals live in the sensor frame, rotation first (the order of a
per-frame ``cov``): ``r = (Log(R_z R_pred^T), t_z - t_pred)`` for a pose,
``r = t_z - t_pred`` for a position.

Each kind is one factor (:class:`DeviceFactor`): its prediction, its
analytic Jacobian over the estimated parameters (link errors, the six
flange-pose errors, the six world-pose errors: :class:`ParameterSet`) and
its noise model, vectorised over frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SetupError
from ..numerics.rotations import exp_so3, invert, left_jacobian, skew
from .kinematics import RobotModel
from .parameters import ParameterSet
from .tables import Table, pose_table, read_pose, read_robot, robot_table

__all__ = ["AUTO", "KINDS", "SENSORS", "DeviceFactor", "DeviceSetup", "Measurement"]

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
    are None when estimated from the data ("auto").
    """

    robot: RobotModel
    kind: str
    sensor: str
    in_world: np.ndarray
    sigma_position: float | None
    sigma_rotation: float | None
    sample_interval: float = 1.0

    @property
    def meas_dim(self) -> int:
        return 6 if self.kind == "pose" else 3

    @classmethod
    def from_dict(cls, data, where: str = "setup") -> DeviceSetup:
        """Build from a parsed ``setup.toml`` with a device ``[measurement]``."""
        top = Table(data, where, SetupError)
        r = top.sub("robot", required=True)
        m = top.sub("measurement", required=True)
        kind = m.string("kind", choices=KINDS)
        sensor = m.string("sensor", "flange", choices=SENSORS)
        sp = _noise(m, "sigma_position")
        sr = _noise(m, "sigma_rotation") if kind == "pose" else None
        on_flange = read_pose(m.sub("on_flange")) if m.has("on_flange") else np.eye(4)
        in_world = read_pose(m.sub("in_world")) if m.has("in_world") else np.eye(4)
        m.done()
        interval = 1.0
        if top.has("motion"):
            mo = top.sub("motion")
            interval = mo.number("sample_interval", 1.0, positive=True)
            mo.done()
        top.done()
        robot = read_robot(r, mount_required=False, then=on_flange)
        r.done()
        in_world.setflags(write=False)
        return cls(robot, kind, sensor, in_world, sp, sr, interval)

    def to_dict(self) -> dict:
        robot = robot_table(self.robot)
        on_flange = robot.pop("mount")
        m = {"kind": self.kind, "sensor": self.sensor,
             "sigma_position": "auto" if self.sigma_position is None else self.sigma_position}
        if self.kind == "pose":
            m["sigma_rotation"] = "auto" if self.sigma_rotation is None else self.sigma_rotation
        m["on_flange"] = on_flange
        m["in_world"] = pose_table(self.in_world)
        return {"robot": robot, "measurement": m,
                "motion": {"sample_interval": self.sample_interval}}

    def parameters(self) -> ParameterSet:
        """Link errors, the flange pose's six and the world pose's six."""
        return ParameterSet(self.robot, mount=True, world=True)

    def factor(self) -> DeviceFactor:
        return DeviceFactor(self)


def _log(R) -> np.ndarray:
    """Rotation vectors of (..., 3, 3) rotations."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


@dataclass(frozen=True, eq=False)
class DeviceFactor:
    """The observation model of a device (module doc): ``predict``,
    ``residual`` and ``jacobian``, vectorised over N frames, and the noise
    groups its rows belong to."""

    setup: DeviceSetup

    @cached_property
    def params(self) -> ParameterSet:
        return self.setup.parameters()

    @property
    def groups(self) -> tuple[str, ...]:
        """Noise group of each residual row (``sigma_rotation``/``sigma_position``)."""
        rows = ("sigma_position",) * 3
        return (("sigma_rotation",) * 3 + rows) if self.setup.kind == "pose" else rows

    def world_pose(self, errors) -> np.ndarray:
        """``W`` with the world errors ``(gamma, g)`` applied:
        ``[Exp(gamma) R_W, t_W + g]``."""
        e = np.asarray(errors, float)[-6:]
        W = np.array(self.setup.in_world)
        W[:3, :3] = exp_so3(e[:3]) @ W[:3, :3]
        W[:3, 3] += e[3:]
        return W

    def _poses(self, arm: RobotModel, W: np.ndarray, q):
        """``(A, B)`` (N, 4, 4) each: sensor and target in the base frame."""
        M = arm.fk(q)
        Wn = np.broadcast_to(W, M.shape)
        return (M, Wn) if self.setup.sensor == "flange" else (Wn, M)

    def predict(self, errors, q) -> np.ndarray:
        """(N, 4, 4) poses or (N, 3) positions of the target in the sensor frame."""
        return self.linearise(errors, q, jacobian=False)[0]

    def residual(self, z, pred) -> np.ndarray:
        """(N, m): measured minus predicted, in the sensor frame (module doc)."""
        if self.setup.kind == "position":
            return z - pred
        rot = _log(z[:, :3, :3] @ np.swapaxes(pred[:, :3, :3], -1, -2))
        return np.concatenate([rot, z[:, :3, 3] - pred[:, :3, 3]], axis=1)

    def jacobian(self, errors, q) -> np.ndarray:
        """(N, m, size): d(prediction)/d(errors) (:meth:`linearise`)."""
        return self.linearise(errors, q)[1]

    def linearise(self, errors, q, jacobian: bool = True):
        """``(prediction, H)`` at ``errors`` for joint angles q (N, n), one
        kinematics pass for both: the prediction as :meth:`predict`, ``H``
        (N, m, size) its derivative in the residual's coordinates (rotation
        as a left perturbation in the sensor frame), or None.

        With the base-frame left twists ``(w, v)`` of A and B per parameter
        (``p -> p + w x p + v``: :meth:`ParameterSet.jacobian`, and for the
        world pose ``w = J_l(gamma) dgamma``, ``v = dg - w x t_W``), the
        target moves relative to the sensor by ``tau = tau_B - tau_A``, and
        in the sensor frame its rotation by ``R_A^T w`` and its position by
        ``R_A^T (w x t_B + v)``.
        """
        q = np.atleast_2d(np.asarray(q, float))
        params = self.params
        e = params.vector(errors)
        arm = params.model(e)
        W = self.world_pose(e)
        A, B = self._poses(arm, W, q)
        Z = invert(A) @ B
        pred = Z if self.setup.kind == "pose" else Z[:, :3, 3]
        if not jacobian:
            return pred, None
        size = params.size
        arm_twist = params.jacobian(arm, q, e)
        world_twist = np.zeros((6, size))
        world_twist[:3, -6:-3] = left_jacobian(e[-6:-3])
        world_twist[3:, -3:] = np.eye(3)
        world_twist[3:, -6:-3] = skew(W[:3, 3]) @ world_twist[:3, -6:-3]
        tau = (world_twist - arm_twist) if self.setup.sensor == "flange" else \
            (arm_twist - world_twist)
        RT = np.swapaxes(A[:, :3, :3], -1, -2)
        w, v = tau[:, :3], tau[:, 3:]
        pos = RT @ (v - skew(B[:, :3, 3]) @ w)
        if self.setup.kind == "position":
            return pred, pos
        return pred, np.concatenate([RT @ w, pos], axis=1)

    def sigmas(self, values: dict) -> np.ndarray:
        """(m,) per-row 1-sigma from ``values`` (group name -> sigma)."""
        return np.array([values[g] for g in self.groups])

