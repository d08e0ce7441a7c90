"""Built-in arms, each a modified-DH table (Craig) with a stereo-rig mount.

Every function returns an immutable :class:`onlinecal.RobotModel`; pass
``mount`` (a (4, 4) transform) to put the rig elsewhere on the last link.
"""

from __future__ import annotations

import numpy as np

from ..numerics.rotations import transform
from .kinematics import RobotModel

__all__ = ["BUILTIN", "panda", "paper_arm", "puma560"]

_HALF_PI = np.pi / 2


def paper_arm(mount=None) -> RobotModel:
    """The seed paper's 3-axis arm (Kay 1995, section IV; docs/model.md section 11).

    Revolute, adjacent joint axes perpendicular (alpha = 0, 90, 90 deg), all
    link lengths 300, offsets 0. The rig sits 300 along x3 with its optical
    axis (rig z) along x3, rig x along y3, rig y along z3.
    """
    if mount is None:
        mount = transform([300.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5])
    return RobotModel.from_mdh(alpha=[0.0, _HALF_PI, _HALF_PI], a=[300.0, 300.0, 300.0],
                               theta_offset=[0.0, 0.0, 0.0], d=[0.0, 0.0, 0.0], mount=mount)


def puma560(mount=None) -> RobotModel:
    """PUMA 560 in Craig's modified-DH table (Craig, *Introduction to
    Robotics*, section 3.7), millimetres: a2 = 431.8, a3 = 20.32, d3 = 149.09,
    d4 = 433.07. Joints 2 and 3 are parallel (alpha_2 = 0), so only d2 + d3
    is identifiable. The rig sits 100 mm out along z6, looking along z6.
    """
    if mount is None:
        mount = transform([0.0, 0.0, 100.0])
    return RobotModel.from_mdh(alpha=[0.0, -_HALF_PI, 0.0, -_HALF_PI, _HALF_PI, -_HALF_PI],
                               a=[0.0, 0.0, 431.8, 20.32, 0.0, 0.0],
                               theta_offset=[0.0] * 6,
                               d=[0.0, 0.0, 149.09, 433.07, 0.0, 0.0], mount=mount)


#: Franka Emika Panda flange: ``Tz(0.107)`` from frame {7} (Franka's table).
PANDA_FLANGE = transform([0.0, 0.0, 0.107])


def panda(rig_on_flange=None) -> RobotModel:
    """Franka Emika Panda, Franka's published modified-DH table, metres.

    ``rig_on_flange`` is the rig pose relative to the flange frame (default:
    0.05 m out along the flange z, looking along it); the model's mount is
    the flange ``Tz(0.107)`` followed by it.
    """
    rig = transform([0.0, 0.0, 0.05]) if rig_on_flange is None else np.asarray(rig_on_flange)
    return RobotModel.from_mdh(alpha=[0.0, -_HALF_PI, _HALF_PI, _HALF_PI, -_HALF_PI, _HALF_PI,
                                      _HALF_PI],
                               a=[0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088],
                               theta_offset=[0.0] * 7,
                               d=[0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0],
                               mount=PANDA_FLANGE @ rig)


#: Built-in models by name (the ``[scenario.robot] model`` key).
BUILTIN = {"paper_arm": paper_arm, "puma560": puma560, "panda": panda}
