"""Serial-arm kinematics in modified Denavit-Hartenberg form, and its
differential error model.

Conventions (Craig; Kay 1995, eq. (1)):

* link transform ``A_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``
  with ``theta_i = q_i + theta_offset_i`` and ``q`` the measured joint angles;
* ``T(q) = A_1 ... A_n A_{n+1}``: base frame {0} to the stereo-rig frame,
  ``A_{n+1}`` being the fixed, known camera mount (``RobotModel.mount``);
* link-error vectors are ordered ``[dtheta_1..n, dalpha_0..n-1, da_0..n-1,
  dd_1..n]`` (``RobotModel.parameter_names``);
* differentials act on the left, in base coordinates:
  ``T' = (I + [[delta x], d; 0, 0]) T`` (Kay eqs. (9)-(16)).

Angles are radians, lengths are in the robot's unit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import check_transform, exp_so3

__all__ = ["MOUNT_PARAMETERS", "PARAMETER_GROUPS", "RobotModel", "joint_values",
           "link_parameter_names", "mount_twist_jacobian", "mount_with_error", "named_vector"]

#: Parameter groups in the order of the link-error vector.
PARAMETER_GROUPS = ("theta", "alpha", "a", "d")

#: Mount (hand-eye) errors ``(delta, d)``, both in frame {n}:
#: ``A_{n+1}' = [Exp(delta) R_mount, t_mount + d]`` (``RobotModel.with_mount_error``).
MOUNT_PARAMETERS = ("mount_rx", "mount_ry", "mount_rz", "mount_x", "mount_y", "mount_z")


def named_vector(values: Mapping[str, float], names, what: str) -> np.ndarray:
    """``values`` (name -> value) as a vector in ``names`` order, absent names
    0; an unknown name raises :class:`onlinecal.SetupError` starting ``what``."""
    unknown = set(values) - set(names)
    if unknown:
        raise SetupError(f"{what}: unknown parameter(s) {sorted(unknown)}; "
                         f"this robot has {list(names)}")
    return np.array([float(values.get(k, 0.0)) for k in names])


def joint_values(q, n: int) -> np.ndarray:
    """``q`` as floats of shape (n,) or (N, n); raises ValueError otherwise."""
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (n,) or q.ndim > 2:
        raise ValueError(f"q: expected shape ({n},) or (N, {n}), got {q.shape}")
    return q


def mount_with_error(mount, error) -> np.ndarray:
    """``mount`` perturbed by ``error = (delta, d)`` (6,), both in the frame
    the mount hangs from: rotation ``Exp(delta)`` before the mount's
    rotation, translation ``d`` added to its offset."""
    e = np.asarray(error, float)
    if e.shape != (6,):
        raise SetupError(f"mount error: expected 6 values (delta, d), got shape {e.shape}")
    M = np.array(mount, dtype=float)
    M[:3, :3] = exp_so3(e[:3]) @ M[:3, :3]
    M[:3, 3] += e[3:]
    return M


def mount_twist_jacobian(R, t) -> np.ndarray:
    """The base-frame left twist of the rig frame per unit mount error
    (:func:`mount_with_error`), from the rotation ``R`` (..., 3, 3) of the
    frame the mount hangs from and the rig origin ``t`` (..., 3): ``delta``
    turns the rig about its origin by ``R delta``, ``d`` shifts it by ``R d``::

        J = [[R,        0],
             [[t]x R,   R]]
    """
    J = np.zeros(R.shape[:-2] + (6, 6))
    J[..., :3, :3] = J[..., 3:, 3:] = R
    J[..., 3:, :3] = np.cross(t[..., None, :], np.swapaxes(R, -1, -2)).swapaxes(-1, -2)
    return J


def link_parameter_names(n: int) -> tuple[str, ...]:
    """Names of the 4n link parameters of an n-joint arm, in link-error-vector order."""
    return (tuple(f"theta{i}" for i in range(1, n + 1)) + tuple(f"alpha{i}" for i in range(n))
            + tuple(f"a{i}" for i in range(n)) + tuple(f"d{i}" for i in range(1, n + 1)))


def _readonly(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=float)
    x.setflags(write=False)
    return x


@dataclass(frozen=True, eq=False)
class RobotModel:
    """An immutable n-joint revolute arm with a rig mount, in modified DH.

    Build it with :meth:`from_mdh` (or take a built-in from
    :mod:`onlinecal.model.robots`); the arrays are read-only so a model can be
    shared between threads and filters (pinocchio's constant ``Model``).

    Attributes
    ----------
    alpha, a, theta_offset, d : (n,) arrays
        ``alpha[i-1] = alpha_{i-1}``, ``a[i-1] = a_{i-1}``,
        ``theta_offset[i-1]``, ``d[i-1] = d_i`` for joint ``i = 1..n``.
    mount : (4, 4) array
        ``A_{n+1}``: the pose of the stereo-rig frame in link frame {n}.
    """

    alpha: np.ndarray
    a: np.ndarray
    theta_offset: np.ndarray
    d: np.ndarray
    mount: np.ndarray

    @classmethod
    def from_mdh(cls, *, alpha, a, theta_offset=None, d=None, mount=None) -> RobotModel:
        """Build a model from a modified-DH table.

        ``alpha``, ``a``, ``theta_offset`` and ``d`` are sequences of length n
        (``theta_offset`` and ``d`` default to zeros); ``mount`` is a (4, 4)
        homogeneous transform (default identity).

        Raises :class:`onlinecal.SetupError` naming the field for inconsistent
        lengths, non-finite entries or a mount that is not a rigid transform.
        """
        columns = {"alpha": alpha, "a": a, "theta_offset": theta_offset, "d": d}
        arrays = {}
        for name, value in columns.items():
            if value is None:
                continue
            arr = np.asarray(value, dtype=float)
            if arr.ndim != 1 or arr.size == 0:
                raise SetupError(f"robot.{name}: expected a non-empty list of numbers, "
                                 f"got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise SetupError(f"robot.{name}: entries must be finite, got {arr.tolist()}")
            arrays[name] = arr
        n = arrays["alpha"].size
        for name, arr in arrays.items():
            if arr.size != n:
                raise SetupError(f"robot.{name}: has {arr.size} entries but robot.alpha has {n}; "
                                 "every DH column needs one entry per joint")
        zeros = np.zeros(n)
        mount = np.eye(4) if mount is None else check_transform(mount, "robot.mount")
        return cls(alpha=_readonly(arrays["alpha"]), a=_readonly(arrays["a"]),
                   theta_offset=_readonly(arrays.get("theta_offset", zeros)),
                   d=_readonly(arrays.get("d", zeros)), mount=_readonly(mount))

    # -- description -------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.alpha.size

    #: the errors add to the table's entries: the error Jacobian at errors
    #: ``e`` is the corrected arm's at zero (``ParameterSet.jacobian``)
    additive_errors = True

    @property
    def parameter_groups(self) -> tuple[str, ...]:
        """Each link parameter's group (``PARAMETER_GROUPS``), in link-error-vector order."""
        return sum(((g,) * self.n for g in PARAMETER_GROUPS), ())

    @property
    def offset_columns(self) -> slice:
        """The joint zero offsets' columns of the error Jacobian (theta_1..n)."""
        return slice(0, self.n)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the 4n link parameters, in link-error-vector order."""
        return link_parameter_names(self.n)

    def record(self) -> dict:
        """The table's exact arrays (a checkpoint's record)."""
        return {"alpha": self.alpha, "a": self.a, "theta_offset": self.theta_offset, "d": self.d,
                "mount": self.mount}

    def parameter_vector(self) -> np.ndarray:
        """The table as one (4n,) vector in link-error-vector order."""
        return np.concatenate([self.theta_offset, self.alpha, self.a, self.d])

    def error_vector(self, errors: Mapping[str, float]) -> np.ndarray:
        """A link-error dict (name -> value) as a (4n,) vector; absent names are 0."""
        return named_vector(errors, self.parameter_names, "link errors")

    def with_errors(self, errors) -> RobotModel:
        """The model with link errors added (a dict by name, or a (4n,) vector)."""
        e = self.error_vector(errors) if isinstance(errors, Mapping) else np.asarray(errors, float)
        if e.shape != (4 * self.n,):
            raise SetupError(f"link errors: expected {4 * self.n} values, got shape {e.shape}")
        n = self.n
        return RobotModel.from_mdh(theta_offset=self.theta_offset + e[:n],
                                   alpha=self.alpha + e[n:2 * n], a=self.a + e[2 * n:3 * n],
                                   d=self.d + e[3 * n:], mount=self.mount)

    def with_mount(self, mount) -> RobotModel:
        """The same arm with another rig mount ``A_{n+1}``."""
        return RobotModel.from_mdh(alpha=self.alpha, a=self.a, theta_offset=self.theta_offset,
                                   d=self.d, mount=mount)

    def with_mount_error(self, error) -> RobotModel:
        """The arm with the mount perturbed by ``error = (delta, d)`` (6,), both
        in frame {n} (:func:`mount_with_error`, ``MOUNT_PARAMETERS``)."""
        return self.with_mount(mount_with_error(self.mount, error))

    # -- kinematics --------------------------------------------------------

    def _joints(self, q) -> np.ndarray:
        return joint_values(q, self.n)

    def link_transforms(self, q) -> np.ndarray:
        """``A_1..A_n`` (eq. (1)): shape (..., n, 4, 4) for q of shape (..., n)."""
        q = self._joints(q)
        theta = q + self.theta_offset
        ct, st = np.cos(theta), np.sin(theta)
        ca, sa = np.cos(self.alpha), np.sin(self.alpha)
        A = np.zeros(q.shape + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 3] = ct, -st, self.a
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st * ca, ct * ca, -sa, -sa * self.d
        A[..., 2, 0], A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = st * sa, ct * sa, ca, ca * self.d
        A[..., 3, 3] = 1.0
        return A

    def frames(self, q) -> np.ndarray:
        """Link frames ``{0}..{n}`` and the rig frame in the base frame.

        Shape (..., n + 2, 4, 4): index 0 is the identity (base), index i is
        ``A_1...A_i``, index n + 1 is the rig frame ``T(q)``.
        """
        A = self.link_transforms(q)
        n = self.n
        F = np.empty(A.shape[:-3] + (n + 2, 4, 4))
        F[..., 0, :, :] = np.eye(4)
        for i in range(n):
            F[..., i + 1, :, :] = F[..., i, :, :] @ A[..., i, :, :]
        F[..., n + 1, :, :] = F[..., n, :, :] @ self.mount
        return F

    def fk(self, q) -> np.ndarray:
        """Forward kinematics ``T(q) = A_1...A_n A_{n+1}``, base to rig frame.

        q of shape (n,) gives (4, 4); a batch (N, n) gives (N, 4, 4).
        """
        A = self.link_transforms(q)
        T = A[..., 0, :, :]
        for i in range(1, self.n):
            T = T @ A[..., i, :, :]
        return T @ self.mount

    def error_jacobian(self, q) -> np.ndarray:
        """The differential error model (Kay eqs. (3)-(16), docs/model.md section 2).

        Returns J of shape (6, 4n) for q of shape (n,), or (N, 6, 4n) for a
        batch: the base-frame left twist ``(delta, d)`` of the rig frame per
        unit error of each link parameter, columns in link-error-vector order.
        With ``z_i``/``o_i`` the axis and origin of frame i and ``x_{i-1}``/
        ``o_{i-1}`` the x axis and origin of frame i-1 (all in base
        coordinates)::

            dtheta_i:   (z_i,      o_i x z_i)
            dalpha_i-1: (x_{i-1},  o_{i-1} x x_{i-1})
            da_i-1:     (0,        x_{i-1})
            dd_i:       (0,        z_i)
        """
        F = self.frames(q)
        n = self.n
        prev, cur = F[..., :n, :3, :], F[..., 1:n + 1, :3, :]
        x_prev, o_prev = prev[..., 0], prev[..., 3]       # (..., n, 3)
        z_cur, o_cur = cur[..., 2], cur[..., 3]
        J = np.zeros(F.shape[:-3] + (6, 4 * n))
        # (..., n, 3) -> (..., 3, n) column blocks
        J[..., :3, 0:n] = np.swapaxes(z_cur, -1, -2)
        J[..., 3:, 0:n] = np.swapaxes(np.cross(o_cur, z_cur), -1, -2)
        J[..., :3, n:2 * n] = np.swapaxes(x_prev, -1, -2)
        J[..., 3:, n:2 * n] = np.swapaxes(np.cross(o_prev, x_prev), -1, -2)
        J[..., 3:, 2 * n:3 * n] = np.swapaxes(x_prev, -1, -2)
        J[..., 3:, 3 * n:] = np.swapaxes(z_cur, -1, -2)
        return J

    def mount_jacobian(self, q) -> np.ndarray:
        """The base-frame left twist of the rig frame per unit mount error
        (``with_mount_error``): (6, 6) for q of shape (n,), (N, 6, 6) for a
        batch (:func:`mount_twist_jacobian` with frame {n})."""
        F = self.frames(q)
        return mount_twist_jacobian(F[..., self.n, :3, :3], F[..., self.n + 1, :3, 3])

    def reach(self) -> float:
        """An upper bound of the distance from the base origin to the rig frame."""
        return float(np.sum(np.abs(self.a)) + np.sum(np.abs(self.d))
                     + np.linalg.norm(self.mount[:3, 3]))

    def __repr__(self) -> str:
        return f"RobotModel(n={self.n}, a={self.a.tolist()}, d={self.d.tolist()})"
