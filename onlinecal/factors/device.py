"""The device factors: a pose (a camera on the flange seeing a fixed board,
say) or a position (a laser tracker's reflector, a motion-capture marker)
per frame, ``Measurement(t, q, z, cov)`` (docs/formats.md "Other measuring
devices").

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

The factor gives its prediction, its analytic Jacobian over the estimated
parameters (link errors, the six flange-pose errors, the six world-pose
errors: :class:`onlinecal.model.parameters.ParameterSet`) and its noise
groups, vectorised over frames; the device filter
(:mod:`onlinecal.estimators.device`) runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ConfigError
from ..model.chain import JointChain
from ..model.config import FilterConfig
from ..model.devices import DeviceSetup, Measurement
from ..model.kinematics import RobotModel
from ..model.parameters import ParameterSet
from ..numerics.rotations import exp_so3, invert, left_jacobian, skew
from .base import check_mount, numbers, time_order
from .device_kernels import DeviceArm, device_rows, rigid
from .stereo_workspace import kernel_chain

__all__ = ["DeviceFactor"]


def _positive_definite(C) -> bool:
    if not np.allclose(C, C.T):
        return False
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return False
    return True


def _log(R) -> np.ndarray:
    """Rotation vectors of (..., 3, 3) rotations."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


@dataclass(frozen=True, eq=False)
class DeviceFactor:
    """The observation model of a device (module doc): ``predict``,
    ``residual`` and ``jacobian``, vectorised over N frames, the noise
    groups its rows belong to, and its frame validation."""

    setup: DeviceSetup
    estimators = ("device",)

    @property
    def kind(self) -> str:
        return self.setup.kind

    @property
    def meas_dim(self) -> int:
        return self.setup.meas_dim

    def check_config(self, cfg: FilterConfig) -> None:
        check_mount(cfg)
        if cfg.estimate_time_offset:
            raise ConfigError("[filter] estimate_time_offset: a device log keeps the time "
                              "stamps as given; set estimator = \"full\" with a [[camera]] "
                              "setup, or estimate_time_offset = false")

    def estimator(self, cfg: FilterConfig) -> str:
        return "device"

    def parameters(self, cfg: FilterConfig) -> ParameterSet:
        """The link errors and the six errors of each device pose."""
        return self.params

    @staticmethod
    def noise(cfg: FilterConfig) -> None:
        """None: a device's noise is its setup's sigmas, or its estimator's estimate."""
        return None

    def validate(self, s, last_t: float | None) -> tuple[str | None, Measurement | None]:
        """``non_finite`` also for a pose that is not rigid or a ``cov`` that is
        not positive definite."""
        try:
            fields = s.t, s.q, s.z, s.cov
        except Exception:                  # not a Measurement: no attributes, or raising ones
            return "bad_shape", None
        shapes = ((), (self.setup.robot.n,), (4, 4) if self.kind == "pose" else (3,))
        t, q, z = (numbers(v, shape) for v, shape in zip(fields, shapes))
        cov = None if fields[3] is None else numbers(fields[3], (self.meas_dim,) * 2)
        if t is None or q is None or z is None or (fields[3] is not None and cov is None):
            return "bad_shape", None
        t = float(t)
        finite = [np.isfinite(v).all() for v in (t, q, z) + (() if cov is None else (cov,))]
        if not all(finite):
            return "non_finite", None
        if z.shape == (4, 4) and not rigid(z):
            return "non_finite", None
        if cov is not None and not _positive_definite(cov):
            return "non_finite", None
        if not time_order(t, last_t):
            return "time_order", None
        return None, Measurement(t, q, z, cov)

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

    @cached_property
    def _arm(self) -> DeviceArm | None:
        """The compiled rows' constant arguments (:mod:`.device_kernels`), or
        None for an arm the compiled chain does not describe (a
        :class:`onlinecal.model.flange_poses.FlangePoseArm`)."""
        robot = self.setup.robot
        if not isinstance(robot, RobotModel | JointChain):
            return None
        return DeviceArm(kernel_chain(robot), np.array(robot.mount, dtype=float),
                         np.array(self.setup.in_world, dtype=float),
                         self.setup.sensor == "flange", self.kind == "pose")

    def rows(self, errors, q, z):
        """``(r, H)``: the residuals (N, m) of the measurements ``z`` (N, 4, 4)
        or (N, 3) at joint angles ``q`` (N, n) and their Jacobians (N, m,
        size) at ``errors``, a (size,) vector or one (N, size) a frame:
        :meth:`residual` of :meth:`linearise`'s prediction, and its ``H``, in
        one compiled call (:func:`.device_kernels.device_rows`; numpy for an
        arm it does not describe)."""
        arm = self._arm
        z = np.ascontiguousarray(z, dtype=float)
        # a new writable array: a read-only one (a broadcast view) is another
        # argument type to the kernel, compiled or loaded in the step
        E = np.empty((z.shape[0], np.shape(errors)[-1]))
        E[:] = errors
        if arm is not None:
            return device_rows(*arm, E, np.ascontiguousarray(q, dtype=float),
                               z.reshape(z.shape[0], -1))
        r, H = np.empty((z.shape[0], self.meas_dim)), np.empty(z.shape[:1] + (self.meas_dim,
                                                                              E.shape[1]))
        for e in np.unique(E, axis=0):
            idx = np.flatnonzero((E == e).all(axis=1))
            pred, H[idx] = self.linearise(e, q[idx])
            r[idx] = self.residual(z[idx], pred)
        return r, H

    def sigmas(self, values: dict) -> np.ndarray:
        """(m,) per-row 1-sigma from ``values`` (group name -> sigma)."""
        return np.array([values[g] for g in self.groups])

