"""A camera setup whose arm is a URDF (``[robot] urdf`` with ``[[camera]]``
tables): read, written back, and calibrated as the same arm's modified-DH
table is; a ``[stereo]`` rig refuses it with the fix."""

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.io.urdf import robot_urdf
from onlinecal.model.chain import JointChain
from onlinecal.model.setup import Setup
from onlinecal.model.tables import pose_table
from onlinecal_sim import stream
from onlinecal_sim.scenario import Scenario, build_world


def _urdf_setup(world, folder):
    """The world's setup with its arm as a URDF file in ``folder``."""
    robot = world.setup.robot
    (folder / "arm.urdf").write_text(robot_urdf(robot.with_mount(np.eye(4))))
    table = world.setup.to_dict(folder)
    table["robot"] = {"urdf": "arm.urdf", "base_link": "base", "tip_link": f"link{robot.n}",
                      "mount": pose_table(robot.mount)}
    return table


def test_pixel_camera_setup_takes_a_urdf_arm(tmp_path):
    """The URDF arm is the table's arm (FK to 1e-12 at the stream's joints),
    its joints are named by the URDF, the setup writes the same file back,
    and a calibration through it accepts the same frames with the same
    consistency: the mean NIS per dof of the two runs agrees to 1e-3 (the
    two error models span the same first-order motions of the rig; a wrong
    chain Jacobian moves the NIS by far more)."""
    world = build_world(Scenario(pixel_cameras=1))
    frames = list(stream(world, samples=150))
    setup = Setup.from_dict(_urdf_setup(world, tmp_path), base=tmp_path)
    assert isinstance(setup.robot, JointChain)
    assert setup.joint_names == setup.robot.names
    assert setup.to_dict(tmp_path)["robot"]["urdf"] == "arm.urdf"
    Q = np.array([f.q for f in frames])
    assert np.abs(setup.robot.fk(Q) - world.setup.robot.fk(Q)).max() < 1e-12
    runs = []
    for s in (world.setup, setup):
        cal = oc.Calibrator(s)
        ests = [cal.step(f) for f in frames]
        runs.append(([e.accepted for e in ests],
                     np.mean([e.nis / e.nis_dof for e in ests if e.nis is not None])))
    (accepted_mdh, nis_mdh), (accepted_urdf, nis_urdf) = runs
    assert accepted_mdh == accepted_urdf
    assert abs(nis_urdf / nis_mdh - 1) < 1e-3


def test_stereo_rig_refuses_a_urdf_arm(tmp_path):
    world = build_world(Scenario())
    with pytest.raises(oc.SetupError, match=r"robot.*urdf.*\[\[camera\]\]"):
        Setup.from_dict(_urdf_setup(world, tmp_path), base=tmp_path)
