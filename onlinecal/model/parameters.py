"""What a calibrator estimates about the arm: the 4n link errors and, when
the hand-eye transform is unknown (``[filter] estimate_mount``), six mount
errors after them (``kinematics.MOUNT_PARAMETERS``); a measuring device
fixed in the world adds the six errors of its pose there
(``WORLD_PARAMETERS``, :mod:`onlinecal.model.devices`); the time offset
between image and joint stamps (``[filter] estimate_time_offset``) is one
more parameter, last (``TIME_OFFSET``).

One small object maps an error vector to the corrected arm and gives the
rig-frame twist Jacobian of the whole vector, so the measurement model,
the batch fit, the bound and the filters never special-case the mount or
the time offset.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import left_jacobian
from .kinematics import MOUNT_PARAMETERS, RobotModel

__all__ = ["LENGTH_PRIOR_REACH", "TIME_OFFSET", "WORLD_PARAMETERS", "ParameterSet",
           "length_prior"]

#: World-pose errors ``(gamma, g)`` in the base frame: ``W' = [Exp(gamma) R_W, t_W + g]``.
WORLD_PARAMETERS = ("world_rx", "world_ry", "world_rz", "world_x", "world_y", "world_z")
#: The camera-to-joint time offset, seconds: the joint angles of an image
#: stamped ``t`` are ``q(t + time_offset)``, to first order ``q + qdot time_offset``.
TIME_OFFSET = "time_offset"
#: a length prior the config leaves unset is the arm's reach over this
LENGTH_PRIOR_REACH = 60.0


def length_prior(reach: float) -> float:
    """The prior 1-sigma of a length error that ``[filter.initial_std]``
    leaves unset: ``reach / LENGTH_PRIOR_REACH`` rounded (in log scale) to
    1, 2 or 5 times a power of ten, so it is in the arm's own unit: 20 for
    the paper arm and the PUMA 560 in millimetres, 0.02 for the Panda in
    metres."""
    scale = reach / LENGTH_PRIOR_REACH
    exponent = math.floor(math.log10(scale))
    mantissa = scale / 10.0 ** exponent
    nearest = min((1, 2, 5, 10), key=lambda c: abs(math.log(mantissa / c)))
    return nearest * 10.0 ** exponent


@dataclass(frozen=True, eq=False)
class ParameterSet:
    """The estimated kinematic parameters of ``robot``: link errors in
    link-error-vector order, then (``mount=True``) the mount errors, then
    (``world=True``) the world pose's, then (``time_offset=True``) the
    camera-to-joint time offset (``TIME_OFFSET``)."""

    robot: RobotModel
    mount: bool = False
    world: bool = False
    time_offset: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        return (self.robot.parameter_names + (MOUNT_PARAMETERS if self.mount else ())
                + (WORLD_PARAMETERS if self.world else ())
                + ((TIME_OFFSET,) if self.time_offset else ()))

    @property
    def size(self) -> int:
        return self.kinematic_size + int(self.time_offset)

    @property
    def link_size(self) -> int:
        """The arm's own error parameters (4n modified-DH ones, 7n of a joint chain)."""
        return len(self.robot.parameter_names)

    @property
    def kinematic_size(self) -> int:
        """The entries that change the arm or a pose (all but the time offset)."""
        return self.link_size + (6 if self.mount else 0) + (6 if self.world else 0)

    @property
    def priority(self) -> tuple[str, ...]:
        """Columns the rank test keeps before the link errors: the mount
        absorbs what the last joint cannot tell from it (dtheta_n, dd_n,
        docs/model.md section 8), so those are the ones pinned; a world pose
        likewise absorbs the base parameters."""
        return self.names[self.link_size:self.kinematic_size]

    def per_parameter(self, values: Mapping[str, float]) -> np.ndarray:
        """One value per parameter, in :attr:`names` order, from per-group
        values: ``theta``, ``alpha``, ``a``, ``d`` for the link errors,
        ``pose_angle`` and ``pose_length`` for the six of the mount and of
        the world pose (rotation, then translation), ``time_offset``."""
        pose = np.repeat([values["pose_angle"], values["pose_length"]], 3)
        groups = [np.array([values[g] for g in self.robot.parameter_groups])]
        groups += [pose] * (int(self.mount) + int(self.world))
        if self.time_offset:
            groups.append([values["time_offset"]])
        return np.concatenate(groups)

    def prior_std(self, cfg, pose_length: float | None = None) -> np.ndarray:
        """The prior 1-sigma of every parameter, ``[filter.initial_std]``
        (``cfg`` a :class:`onlinecal.model.config.FilterConfig`): its link
        groups, ``mount_angle`` and ``mount_length`` for both poses (or
        ``pose_length``, a device's reach), ``time_offset_std``; a length
        the config leaves None is :func:`length_prior` of the arm's reach."""
        length = length_prior(self.robot.reach())

        def given(std):
            return length if std is None else std

        return self.per_parameter({
            "theta": cfg.std_theta, "alpha": cfg.std_alpha, "a": given(cfg.std_a),
            "d": given(cfg.std_d), "pose_angle": cfg.std_mount_angle,
            "pose_length": given(cfg.std_mount_length) if pose_length is None else pose_length,
            "time_offset": cfg.time_offset_std})

    def vector(self, errors) -> np.ndarray:
        """A dict by name (absent names 0) or a vector, as a (size,) vector."""
        if isinstance(errors, Mapping):
            unknown = set(errors) - set(self.names)
            if unknown:
                raise SetupError(f"errors: unknown parameter(s) {sorted(unknown)}; "
                                 f"estimated are {list(self.names)}")
            return np.array([float(errors.get(k, 0.0)) for k in self.names])
        e = np.asarray(errors, float)
        if e.shape != (self.size,):
            raise SetupError(f"errors: expected {self.size} values, got shape {e.shape}")
        return e

    def model(self, errors) -> RobotModel:
        """The arm with ``errors`` applied."""
        e = self.vector(errors)
        m = self.link_size
        arm = self.robot.with_errors(e[:m])
        return arm.with_mount_error(e[m:m + 6]) if self.mount else arm

    def joints(self, s, errors):
        """``(q', rate)`` of the frame ``s`` (a :class:`.sample.Sample`):
        when the offset is estimated, its joint angles ``q' = q(t +
        time_offset)`` to second order about the time its ``q``, ``qdot``
        and ``qddot`` (None: 0) are of, ``t + s.joints_at``, and ``rate =
        dq'/d time_offset``; else ``(s.q, None)``."""
        if not self.time_offset:
            return s.q, None
        d = float(errors[-1]) - s.joints_at
        if s.qddot is None:
            return s.q + d * s.qdot, s.qdot
        return s.q + d * (s.qdot + 0.5 * d * s.qddot), s.qdot + d * s.qddot

    def jacobian(self, arm: RobotModel, q, errors, rate=None) -> np.ndarray:
        """(6, size) (or (N, 6, size)): the base-frame left twist of the rig
        per unit change of each entry of ``errors``, at ``arm = model(errors)``
        and the joint angles ``q`` (with their ``rate``: :meth:`joints`).
        The mount rotation enters as ``Exp(delta)``, so its columns carry the
        left Jacobian of SO(3) at ``delta`` (exact, not only near 0); the
        world pose's columns are zero (it does not move the rig). A joint
        angle enters as ``theta_i = q_i + offset_i``, so the time offset's
        column is the joint offsets' columns times ``rate`` (needed then)."""
        m = self.link_size
        J = arm.error_jacobian(q) if self.robot.additive_errors else \
            self.robot.error_jacobian(q, np.asarray(errors, float)[:m])
        blocks = [J]
        if self.mount:
            Jm = arm.mount_jacobian(q)
            Jm[..., :3] = Jm[..., :3] @ left_jacobian(np.asarray(errors, float)[m:m + 3])
            blocks += [Jm] + ([np.zeros_like(Jm)] if self.world else [])
        if self.time_offset:
            blocks.append(J[..., self.robot.offset_columns] @ np.asarray(rate, float)[..., None])
        return blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=-1)
