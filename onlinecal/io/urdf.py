"""The corrected arm as a URDF (``onlinecal calibrate --urdf``).

Each revolute joint ``i`` carries the modified-DH link transform of eq. (1)
at ``q_i = 0`` in its origin, ``Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_offset_i)
Tz(d_i)``, and turns about its z axis: ``Rz(q + offset) Tz(d) = Rz(offset)
Tz(d) Rz(q)`` because a rotation and a translation along the same axis
commute. The rig mount ``A_{n+1}`` is a fixed joint to the link ``rig``.
Origins are written as ``xyz`` and fixed-axis ``rpy``
(``R = Rz(yaw) Ry(pitch) Rx(roll)``) with 17 significant digits.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np
from scipy.spatial.transform import Rotation

from .. import __version__
from ..model.kinematics import RobotModel
from .logs import write_atomic

__all__ = ["robot_urdf", "write_urdf"]


def _origin(T) -> str:
    xyz = " ".join(repr(float(v)) for v in T[:3, 3])
    rpy = " ".join(repr(float(v)) for v in Rotation.from_matrix(T[:3, :3]).as_euler("xyz"))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def robot_urdf(robot: RobotModel, name: str = "onlinecal_corrected") -> str:
    """URDF text of ``robot``: links ``base``, ``link1..n``, ``rig``; joint
    ``i``'s origin is ``A_i`` at ``q = 0``."""
    origins = robot.link_transforms(np.zeros(robot.n))
    lines = ['<?xml version="1.0"?>',
             f"<!-- corrected modified-DH arm written by onlinecal {__version__}; "
             "lengths in the robot's unit, angles in radians -->",
             f"<robot name={quoteattr(name)}>", '  <link name="base"/>']
    parent = "base"
    for i in range(robot.n):
        child = f"link{i + 1}"
        lines += [f'  <link name="{child}"/>',
                  f'  <joint name="joint{i + 1}" type="continuous">',
                  f'    <parent link="{parent}"/>', f'    <child link="{child}"/>',
                  f"    {_origin(origins[i])}", '    <axis xyz="0 0 1"/>',
                  "  </joint>"]
        parent = child
    lines += ['  <link name="rig"/>', '  <joint name="mount" type="fixed">',
              f'    <parent link="{parent}"/>', '    <child link="rig"/>',
              f"    {_origin(robot.mount)}", "  </joint>", "</robot>"]
    return "\n".join(lines) + "\n"


def write_urdf(path, robot: RobotModel, name: str = "onlinecal_corrected") -> None:
    write_atomic(path, robot_urdf(robot, name))
