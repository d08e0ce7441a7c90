"""A setup's modified-DH arm as a URDF: the same arm through the URDF path
(:class:`onlinecal.model.chain.JointChain`), for tests and benchmarks that
compare the two on the same frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from onlinecal.io.urdf import robot_urdf

__all__ = ["as_urdf"]


def as_urdf(setup, folder: Path):
    """``setup`` (a camera :class:`onlinecal.Setup` or a
    :class:`onlinecal.model.devices.DeviceSetup`) with its modified-DH arm
    written to ``folder/arm.urdf`` (links ``base`` .. ``link{n}``,
    :func:`onlinecal.io.urdf.robot_urdf`) and read back through
    ``[robot] urdf``; the mount stays where the setup keeps it."""
    robot = setup.robot
    (Path(folder) / "arm.urdf").write_text(robot_urdf(robot.with_mount(np.eye(4))))
    table = setup.to_dict(folder)
    kept = {k: v for k, v in table["robot"].items() if k == "mount"}
    table["robot"] = {"urdf": "arm.urdf", "base_link": "base", "tip_link": f"link{robot.n}",
                      **kept}
    return type(setup).from_dict(table, base=Path(folder))
