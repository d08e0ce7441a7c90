"""A serial chain of URDF joints and its per-joint error model.

Conventions (URDF; scipy ``Rotation`` style):

* joint i's frame is ``F_i = F_{i-1} origin_i M_i(q_i)`` with ``F_0`` the
  base link, ``origin_i`` the joint's ``<origin>`` (fixed joints between two
  moving joints folded into it) and ``M_i`` the joint motion: a rotation by
  ``q_i`` about its unit ``axis`` (revolute, continuous) or a translation by
  ``q_i`` along it (prismatic);
* ``T(q) = F_n tip mount``: ``tip`` is the tip link (the flange) in the last
  moving joint's frame (the fixed joints after it), ``mount`` the rig frame
  in the tip link;
* ``rpy`` is URDF's fixed-axis roll-pitch-yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``;
* the error model names seven parameters per moving joint J, ``J.x J.y J.z
  J.roll J.pitch J.yaw J.offset`` (``ERROR_PARAMETERS``), joint after joint:
  ``origin' = origin Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll)`` and
  ``q' = q + offset``;
* differentials act on the left, in base coordinates, as in
  :class:`onlinecal.model.kinematics.RobotModel`:
  ``T' = (I + [[delta x], d; 0, 0]) T``. The twist is the same for the tip
  and the rig frame, which are rigidly attached to frame {n}.

Angles are radians, lengths in the URDF's unit (metres in a URDF file).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import check_transform, skew
from .kinematics import (
    RobotModel,
    joint_values,
    mount_twist_jacobian,
    mount_with_error,
    named_vector,
)

__all__ = ["ERROR_PARAMETERS", "JOINT_KINDS", "JointChain", "LimitViolations", "rpy_matrix",
           "rpy_nearest"]

#: The moving joint types a chain holds (URDF's names).
JOINT_KINDS = ("revolute", "continuous", "prismatic")

#: A moving joint's error parameters, in the order of its block of the error vector.
ERROR_PARAMETERS = ("x", "y", "z", "roll", "pitch", "yaw", "offset")


def _readonly(x) -> np.ndarray:
    x = np.array(x, dtype=float)
    x.setflags(write=False)
    return x


def _elementary(axis: int, angle) -> np.ndarray:
    """Rotations by ``angle`` (...,) about the coordinate axis ``axis``: (..., 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    R = np.zeros(angle.shape + (3, 3))
    R[..., axis, axis] = 1.0
    R[..., j, j], R[..., j, k], R[..., k, j], R[..., k, k] = c, -s, s, c
    return R


def rpy_matrix(rpy) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` of (..., 3) ``[roll, pitch, yaw]``: (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=float)
    return (_elementary(2, rpy[..., 2]) @ _elementary(1, rpy[..., 1])
            @ _elementary(0, rpy[..., 0]))


def rpy_nearest(R, near=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The ``[roll, pitch, yaw]`` of a rotation matrix nearest ``near``.

    ``R = Rz(yaw) Ry(pitch) Rx(roll)`` has two solutions, ``(r, p, y)`` and
    ``(r + pi, pi - p, y + pi)``, each up to 2 pi per angle; the one closest
    to ``near`` is returned, so a slightly corrected origin keeps its
    numbers' branch. Roll comes from the third row, then yaw from
    ``R Rx(roll)^T Ry(pitch)^T = Rz(yaw)``: the product stays exact even at
    pitch near +-pi/2, where only roll -+ yaw is determined (there, below
    ``|cos pitch| < 1e-12``, roll is kept at ``near``'s).
    """
    R = np.asarray(R, dtype=float)
    near = np.asarray(near, dtype=float)
    cp = np.hypot(R[0, 0], R[1, 0])
    best, gap = None, np.inf
    for sign in (1.0, -1.0):
        pitch = np.arctan2(-R[2, 0], sign * cp)
        roll = near[0] if cp < 1e-12 else np.arctan2(sign * R[2, 1], sign * R[2, 2])
        M = R @ (_elementary(1, pitch) @ _elementary(0, roll)).T
        rpy = np.array([roll, pitch, np.arctan2(M[1, 0], M[0, 0])])
        rpy += 2 * np.pi * np.round((near - rpy) / (2 * np.pi))
        if np.linalg.norm(rpy - near) < gap:
            best, gap = rpy, np.linalg.norm(rpy - near)
    return best


def axis_rotation(axes, angles) -> np.ndarray:
    """Rotations by ``angles`` (..., n) about the unit ``axes`` (n, 3):
    (..., n, 3, 3), Rodrigues' ``I + sin t K + (1 - cos t) K^2``."""
    K = skew(np.asarray(axes, dtype=float).reshape(-1, 3))
    angles = np.asarray(angles, dtype=float)[..., None, None]
    return np.eye(3) + np.sin(angles) * K + (1 - np.cos(angles)) * (K @ K)


@dataclass(frozen=True)
class LimitViolations:
    """Where joint values leave a chain's limits: ``count`` rows (of ``rows``)
    with at least one joint outside, the ``worst`` joint's name, how far it is
    outside (rad or length) and at which row; ``worst`` is None when none is.
    ``by_joint`` maps each joint that leaves them to its rows outside."""

    count: int
    rows: int
    worst: str | None
    excess: float
    row: int
    by_joint: Mapping[str, int] = field(default_factory=dict)

    def __str__(self) -> str:
        if self.worst is None:
            return f"all {self.rows} joint rows inside the limits"
        return (f"{self.count} of {self.rows} joint rows outside the limits; worst: "
                f"{self.worst} by {self.excess:.6g} at row {self.row}")

    def record(self) -> dict:
        """The report as ``result.json`` ``joint_limits`` (docs/formats.md)."""
        return {"frames": self.rows, "outside": self.count, "by_joint": dict(self.by_joint),
                "worst_joint": self.worst, "worst_excess": self.excess if self.worst else None,
                "worst_frame": self.row if self.worst else None}


@dataclass(frozen=True, eq=False)
class JointChain:
    """An immutable serial chain of revolute, continuous and prismatic joints.

    Build it with :meth:`build`, :meth:`from_robot` (a modified-DH arm) or
    :func:`onlinecal.model.urdf.read_urdf`; the arrays are read-only so a
    chain can be shared between threads and filters.

    Attributes
    ----------
    names, kinds : tuples of n strings
        The moving joints' names and types (``JOINT_KINDS``), base to tip.
    origins : (n, 4, 4) array
        Each moving joint's origin in the previous joint's frame.
    axes : (n, 3) array
        Unit joint axes, in the joint's own frame.
    lower, upper : (n,) arrays
        Joint limits (continuous joints: -inf, inf).
    tip, mount : (4, 4) arrays
        The tip link in frame {n}; the rig frame in the tip link.
    base_link, tip_link : str
        The links the chain runs between.
    """

    names: tuple
    kinds: tuple
    origins: np.ndarray
    axes: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    tip: np.ndarray
    mount: np.ndarray
    base_link: str
    tip_link: str

    @classmethod
    def build(cls, names, kinds, origins, axes, limits=None, *, tip=None, mount=None,
              links=("base", "tip")) -> JointChain:
        """Check and freeze a chain; ``limits`` is ``(lower, upper)``, two (n,)
        sequences (None: unbounded), ``tip`` and ``mount`` default to the
        identity, ``links`` is ``(base_link, tip_link)``. Raises
        :class:`onlinecal.SetupError` naming the joint."""
        names, kinds = tuple(names), tuple(kinds)
        n = len(names)
        if n == 0 or len(kinds) != n or len(set(names)) != n:
            raise SetupError(f"joint chain: expected n >= 1 distinct joint names with one type "
                             f"each, got names {list(names)} and types {list(kinds)}")
        bad = [k for k in kinds if k not in JOINT_KINDS]
        if bad:
            raise SetupError(f"joint chain: type {bad[0]!r} is not one of {list(JOINT_KINDS)}")
        origins = np.array([check_transform(T, f"joint {j} origin")
                            for j, T in zip(names, np.asarray(origins, float).reshape(n, 4, 4))])
        axes = np.asarray(axes, dtype=float).reshape(n, 3)
        norms = np.linalg.norm(axes, axis=1)
        if not np.all(norms > 1e-9):
            raise SetupError(f"joint {names[int(np.argmin(norms))]}: the axis must not be zero")
        lower, upper = (np.full(n, -np.inf), np.full(n, np.inf)) if limits is None else \
            (np.array(v, dtype=float).reshape(n) for v in limits)
        for i, k in enumerate(kinds):
            if k == "continuous":
                lower[i], upper[i] = -np.inf, np.inf
            elif not lower[i] <= upper[i]:
                raise SetupError(f"joint {names[i]}: lower limit {lower[i]} is above the "
                                 f"upper limit {upper[i]}")
        tip = np.eye(4) if tip is None else check_transform(tip, "chain tip")
        mount = np.eye(4) if mount is None else check_transform(mount, "robot.mount")
        return cls(names, kinds, _readonly(origins), _readonly(axes / norms[:, None]),
                   _readonly(lower), _readonly(upper), _readonly(tip), _readonly(mount),
                   str(links[0]), str(links[1]))

    @classmethod
    def from_robot(cls, robot: RobotModel, names=None) -> JointChain:
        """The modified-DH arm as a chain of continuous joints about z: joint
        i's origin is ``Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_offset_i)
        Tz(d_i)`` (``A_i`` at q = 0), links ``base`` to ``link{n}``, the
        mount kept; names default to ``joint1..n`` (as ``--urdf`` writes)."""
        n = robot.n
        names = tuple(f"joint{i + 1}" for i in range(n)) if names is None else tuple(names)
        return cls.build(names, ("continuous",) * n, robot.link_transforms(np.zeros(n)),
                         np.tile([0.0, 0.0, 1.0], (n, 1)), mount=robot.mount,
                         links=("base", f"link{n}"))

    # -- description -------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of moving joints."""
        return len(self.names)

    @property
    def prismatic(self) -> np.ndarray:
        """(n,) bool: which joints translate."""
        return np.array([k == "prismatic" for k in self.kinds])

    def record(self) -> dict:
        """The chain's exact contents (a checkpoint's record; :meth:`from_record`)."""
        return {"names": list(self.names), "kinds": list(self.kinds), "origins": self.origins,
                "axes": self.axes, "lower": self.lower, "upper": self.upper, "tip": self.tip,
                "mount": self.mount, "links": [self.base_link, self.tip_link]}

    @classmethod
    def from_record(cls, rec: dict) -> JointChain:
        """The chain of :meth:`record`, bit for bit."""
        return cls(tuple(rec["names"]), tuple(rec["kinds"]),
                   *(_readonly(rec[k]) for k in ("origins", "axes", "lower", "upper", "tip",
                                                 "mount")),
                   str(rec["links"][0]), str(rec["links"][1]))

    #: the corrections compose with the origins: the error Jacobian at errors
    #: ``e`` is :meth:`error_jacobian` ``(q, e)`` of the nominal chain
    additive_errors = False

    @property
    def parameter_groups(self) -> tuple[str, ...]:
        """Each error parameter's prior group (``[filter.initial_std]``):
        ``a`` (a length) for x, y, z, ``alpha`` (a link angle) for roll,
        pitch, yaw, and for the offset ``theta`` (a joint zero) or, for a
        prismatic joint, ``d``."""
        return sum((("a",) * 3 + ("alpha",) * 3 + ("d" if k == "prismatic" else "theta",)
                    for k in self.kinds), ())

    @property
    def offset_columns(self) -> slice:
        """The joint zero offsets' columns of the error Jacobian (each ``J.offset``)."""
        return slice(6, 7 * self.n, 7)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The 7n error parameters ``J.x .. J.offset``, joint after joint."""
        return tuple(f"{j}.{p}" for j in self.names for p in ERROR_PARAMETERS)

    def error_vector(self, errors: Mapping[str, float]) -> np.ndarray:
        """An error dict (name -> value) as a (7n,) vector; absent names are 0."""
        return named_vector(errors, self.parameter_names, "joint errors")

    def _errors(self, errors) -> np.ndarray:
        """Errors (dict, (7n,) vector or None) as an (n, 7) array."""
        if errors is None:
            return np.zeros((self.n, 7))
        e = self.error_vector(errors) if isinstance(errors, Mapping) else \
            np.asarray(errors, dtype=float)
        if e.shape != (7 * self.n,):
            raise SetupError(f"joint errors: expected {7 * self.n} values, got shape {e.shape}")
        return e.reshape(self.n, 7)

    def corrections(self, errors) -> np.ndarray:
        """Each joint's correction as (n, 4, 4) transforms: ``Trans(x, y, z)
        Rz(yaw) Ry(pitch) Rx(roll) M(offset)``, the joint's zero offset folded
        in as a motion of the joint. ``origin corrections[i]`` is the
        calibrated origin of a chain whose ``q`` needs no offset."""
        e = self._errors(errors)
        C = np.tile(np.eye(4), (self.n, 1, 1))
        C[:, :3, :3] = rpy_matrix(e[:, 3:6])
        C[:, :3, 3] = e[:, :3]
        return C @ self.motions(e[:, 6])

    def with_errors(self, errors) -> JointChain:
        """The calibrated chain (a dict by name, or a (7n,) vector): its
        origins carry the corrections and the offsets (:meth:`corrections`)."""
        return replace(self, origins=_readonly(self.origins @ self.corrections(errors)))

    def with_mount(self, mount) -> JointChain:
        """The same chain with another rig frame in the tip link."""
        return replace(self, mount=_readonly(check_transform(mount, "robot.mount")))

    def with_mount_error(self, error) -> JointChain:
        """The chain with the mount perturbed by ``error = (delta, d)`` (6,),
        both in the tip link (:func:`onlinecal.model.kinematics.mount_with_error`)."""
        return self.with_mount(mount_with_error(self.mount, error))

    def reach(self) -> float:
        """An upper bound of the distance from the base origin to the rig
        frame at q inside the limits (prismatic strokes counted at their
        largest limit)."""
        stroke = np.where(self.prismatic, np.maximum(np.abs(self.lower), np.abs(self.upper)), 0)
        return float(np.sum(np.linalg.norm(self.origins[:, :3, 3], axis=1)) + np.sum(stroke)
                     + np.linalg.norm(self.tip[:3, 3]) + np.linalg.norm(self.mount[:3, 3]))

    def __repr__(self) -> str:
        return f"JointChain({self.base_link} -> {self.tip_link}, joints={list(self.names)})"

    # -- kinematics --------------------------------------------------------

    def _joints(self, q) -> np.ndarray:
        return joint_values(q, self.n)

    def motions(self, q) -> np.ndarray:
        """The joint motions ``M_i(q_i)``: (..., n, 4, 4) for q of shape (..., n)."""
        q = np.asarray(q, dtype=float)
        prismatic = self.prismatic
        M = np.zeros(q.shape + (4, 4))
        M[..., :3, :3] = np.where(prismatic[:, None, None], np.eye(3),
                                  axis_rotation(self.axes, np.where(prismatic, 0.0, q)))
        M[..., :3, 3] = np.where(prismatic[:, None], self.axes * q[..., None], 0.0)
        M[..., 3, 3] = 1.0
        return M

    def frames(self, q) -> np.ndarray:
        """Joint frames ``{0}..{n}`` and the rig frame in the base frame:
        (..., n + 2, 4, 4), index 0 the identity, index i ``F_i``, index n + 1
        the rig frame ``T(q)``."""
        A = self.origins @ self.motions(self._joints(q))
        n = self.n
        F = np.empty(A.shape[:-3] + (n + 2, 4, 4))
        F[..., 0, :, :] = np.eye(4)
        for i in range(n):
            F[..., i + 1, :, :] = F[..., i, :, :] @ A[..., i, :, :]
        F[..., n + 1, :, :] = F[..., n, :, :] @ (self.tip @ self.mount)
        return F

    def fk(self, q) -> np.ndarray:
        """Forward kinematics ``T(q)``, base to rig frame: (4, 4) for q of
        shape (n,), (N, 4, 4) for a batch (N, n)."""
        return self.frames(q)[..., -1, :, :]

    def error_jacobian(self, q, errors=None) -> np.ndarray:
        """The base-frame left twist ``(delta, d)`` of the rig (or tip) frame
        per unit error of each parameter, at the errors ``errors`` (None:
        zero): (6, 7n) for q of shape (n,), (N, 6, 7n) for a batch, columns
        in ``parameter_names`` order. With ``P = F_{i-1} origin_i`` (axes
        ``p_x, p_y, p_z``), ``o`` the corrected origin's position, ``R_z =
        Rz(yaw)``, ``R_y = Ry(pitch)`` and ``a`` the joint axis in base
        coordinates after the correction::

            x, y, z:  (0, p_x), (0, p_y), (0, p_z)
            yaw:      (w, o x w),  w = p_z
            pitch:    (w, o x w),  w = P R_z e_y
            roll:     (w, o x w),  w = P R_z R_y e_x
            offset:   (a, o x a) revolute, (0, a) prismatic
        """
        q = self._joints(q)
        e = self._errors(errors)
        Rz, Ry = _elementary(2, e[:, 5]), _elementary(1, e[:, 4])
        Rc = rpy_matrix(e[:, 3:6])
        M = self.motions(q + e[:, 6])
        prismatic = self.prismatic
        J = np.zeros(q.shape[:-1] + (6, 7 * self.n))
        F = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
        for i in range(self.n):
            P = F @ self.origins[i]
            Rp = P[..., :3, :3]
            o = P[..., :3, 3] + Rp @ e[i, :3]
            w = np.stack([Rp @ (Rz[i] @ Ry[i])[:, 0], Rp @ Rz[i][:, 1], Rp[..., 2],
                          Rp @ (Rc[i] @ self.axes[i])], axis=-1)          # (..., 3, 4)
            block = J[..., :, 7 * i:7 * i + 7]
            block[..., 3:, :3] = Rp
            block[..., :3, 3:7] = w
            block[..., 3:, 3:7] = np.cross(o[..., None, :], np.swapaxes(w, -1, -2)).swapaxes(-1, -2)
            if prismatic[i]:
                block[..., :3, 6], block[..., 3:, 6] = 0.0, w[..., 3]
            Q = np.array(P)
            Q[..., :3, :3], Q[..., :3, 3] = Rp @ Rc[i], o
            F = Q @ M[..., i, :, :]
        return J

    def mount_jacobian(self, q) -> np.ndarray:
        """The base-frame left twist of the rig frame per unit mount error
        (``with_mount_error``, in the tip link): (6, 6) for q of shape (n,),
        (N, 6, 6) for a batch (``mount_twist_jacobian`` of the tip link)."""
        F = self.frames(q)
        return mount_twist_jacobian(F[..., self.n, :3, :3] @ self.tip[:3, :3],
                                    F[..., self.n + 1, :3, 3])

    # -- joint limits ------------------------------------------------------

    def limit_violations(self, q, tolerance: float = 0.0) -> LimitViolations:
        """How many rows of ``q`` (N, n) leave the limits by more than
        ``tolerance``, and the joint that leaves them furthest."""
        q = np.atleast_2d(self._joints(q))
        excess = np.maximum(self.lower - q, q - self.upper)            # (N, n), > 0 outside
        outside = excess > tolerance
        if not outside.any():
            return LimitViolations(0, q.shape[0], None, 0.0, -1)
        row, col = np.unravel_index(int(np.argmax(excess)), excess.shape)
        by_joint = {j: int(c) for j, c in zip(self.names, outside.sum(axis=0)) if c}
        return LimitViolations(int(outside.any(axis=1).sum()), q.shape[0], self.names[col],
                               float(excess[row, col]), int(row), by_joint)
