"""A camera setup whose arm is a URDF (``[robot] urdf`` with ``[[camera]]``
tables or a ``[stereo]`` rig): read, written back, and calibrated as the
same arm's modified-DH table is; Kay's two stages refuse it with the fix."""

import dataclasses

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.model.chain import JointChain
from onlinecal_sim import stream
from onlinecal_sim.scenario import Scenario, build_world
from onlinecal_sim.urdf_arm import as_urdf


@pytest.mark.parametrize("pixel_cameras", [1, 0])
def test_camera_setup_takes_a_urdf_arm(tmp_path, pixel_cameras):
    """The URDF arm is the table's arm (FK to 1e-12 at the stream's joints),
    its joints are named by the URDF, the setup writes the same file back,
    and a calibration through it (one pixel camera: the reference model's
    kinematics; a stereo rig: the compiled chain's ``JOINTS`` kind) accepts
    the same frames with the same consistency: the mean NIS per dof of the
    two runs agrees to 1e-3 (the two error models span the same first-order
    motions of the rig; a wrong chain Jacobian moves the NIS by far more)."""
    world = build_world(Scenario(pixel_cameras=pixel_cameras))
    frames = list(stream(world, samples=150))
    setup = as_urdf(world.setup, tmp_path)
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


def test_two_stage_refuses_a_urdf_arm(tmp_path):
    world = build_world(Scenario())
    setup = as_urdf(world.setup, tmp_path)
    cfg = oc.Config().filter
    with pytest.raises(oc.ConfigError, match=r"two_stage.*modified-DH.*\"full\""):
        oc.Calibrator(setup, dataclasses.replace(cfg, estimator="two_stage"))
