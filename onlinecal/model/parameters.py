"""What a calibrator estimates about the arm: the 4n link errors and, when
the hand-eye transform is unknown (``[filter] estimate_mount``), six mount
errors after them (``kinematics.MOUNT_PARAMETERS``); a measuring device
fixed in the world adds the six errors of its pose there
(``WORLD_PARAMETERS``, :mod:`onlinecal.model.devices`).

One small object maps an error vector to the corrected arm and gives the
rig-frame twist Jacobian of the whole vector, so the measurement model,
the batch fit, the bound and the filters never special-case the mount.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import left_jacobian
from .kinematics import MOUNT_PARAMETERS, RobotModel

__all__ = ["WORLD_PARAMETERS", "ParameterSet"]

#: World-pose errors ``(gamma, g)`` in the base frame: ``W' = [Exp(gamma) R_W, t_W + g]``.
WORLD_PARAMETERS = ("world_rx", "world_ry", "world_rz", "world_x", "world_y", "world_z")


@dataclass(frozen=True, eq=False)
class ParameterSet:
    """The estimated kinematic parameters of ``robot``: link errors in
    link-error-vector order, then (``mount=True``) the mount errors, then
    (``world=True``) the world pose's."""

    robot: RobotModel
    mount: bool = False
    world: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        return (self.robot.parameter_names + (MOUNT_PARAMETERS if self.mount else ())
                + (WORLD_PARAMETERS if self.world else ()))

    @property
    def size(self) -> int:
        return 4 * self.robot.n + (6 if self.mount else 0) + (6 if self.world else 0)

    @property
    def priority(self) -> tuple[str, ...]:
        """Columns the rank test keeps before the link errors: the mount
        absorbs what the last joint cannot tell from it (dtheta_n, dd_n,
        docs/model.md section 8), so those are the ones pinned; a world pose
        likewise absorbs the base parameters."""
        return self.names[4 * self.robot.n:]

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
        m = 4 * self.robot.n
        arm = self.robot.with_errors(e[:m])
        return arm.with_mount_error(e[m:m + 6]) if self.mount else arm

    def jacobian(self, arm: RobotModel, q, errors) -> np.ndarray:
        """(6, size) (or (N, 6, size)): the base-frame left twist of the rig
        per unit change of each entry of ``errors``, at ``arm = model(errors)``.
        The mount rotation enters as ``Exp(delta)``, so its columns carry the
        left Jacobian of SO(3) at ``delta`` (exact, not only near 0); the
        world pose's columns are zero (it does not move the rig)."""
        J = arm.error_jacobian(q)
        if not self.mount:
            return J
        m = 4 * self.robot.n
        Jm = arm.mount_jacobian(q)
        Jm[..., :3] = Jm[..., :3] @ left_jacobian(np.asarray(errors, float)[m:m + 3])
        blocks = [J, Jm] + ([np.zeros_like(Jm)] if self.world else [])
        return np.concatenate(blocks, axis=-1)
