"""Real robot descriptions from the test extra's packages (example-robot-data,
rtb-data: installed files, nothing fetched) and pinocchio as the independent
URDF parser the chain is checked against."""

from importlib.metadata import distribution
from pathlib import Path

import numpy as np
from clirun import run_cli

EXAMPLE_ROBOTS = Path(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots"))
RTB_XACRO = Path(distribution("rtb-data").locate_file("rtbdata/xacro"))
IIWA = RTB_XACRO / "kuka_description" / "kuka_lbr_iiwa"
PUMA = RTB_XACRO / "unimation_puma560_description"

#: name -> (file, base_link, tip_link, packages, moving joints)
FIXTURES = {
    "panda": (EXAMPLE_ROBOTS / "panda_description/urdf/panda.urdf", "panda_link0",
              "panda_hand_tcp", {}, 7),
    "ur5": (EXAMPLE_ROBOTS / "ur_description/urdf/ur5_robot.urdf", "base_link", "tool0", {}, 6),
    "iiwa14": (IIWA / "urdf/lbr_iiwa_14_r820.urdf", "base_link", "tool0", {}, 7),
    "puma560": (PUMA / "urdf/puma560_robot.urdf", "link1", "link7", {}, 6),
    "iiwa14_xacro": (IIWA / "urdf/lbr_iiwa_14_r820.xacro", "base_link", "tool0",
                     {"kuka_lbr_iiwa_support": IIWA}, 7),
    "puma560_xacro": (PUMA / "urdf/puma560_robot.urdf.xacro", "link1", "link7", {}, 6),
    "panda_finger": (EXAMPLE_ROBOTS / "panda_description/urdf/panda.urdf", "panda_link0",
                     "panda_leftfinger", {}, 8),
}


def random_q(chain, rng, count):
    """``count`` configurations uniform inside the limits (unbounded: +-pi)."""
    lower = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    upper = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    return rng.uniform(lower, upper, (count, chain.n))


def pinocchio_fk(urdf_text, chain, Q, base_link=None, tip_link=None):
    """pinocchio's pose of ``tip_link`` in ``base_link`` for each row of Q
    (joint values in ``chain.names`` order; the other joints at neutral):
    (N, 4, 4)."""
    import pinocchio as pin

    model = pin.buildModelFromXML(urdf_text)
    data = model.createData()
    base = model.getFrameId(base_link or chain.base_link)
    tip = model.getFrameId(tip_link or chain.tip_link)
    joints = [model.joints[model.getJointId(name)] for name in chain.names]
    out = np.empty((len(Q), 4, 4))
    for k, q in enumerate(Q):
        qp = pin.neutral(model)
        for joint, v in zip(joints, q):
            if joint.nq == 2:            # continuous: (cos, sin)
                qp[joint.idx_q:joint.idx_q + 2] = np.cos(v), np.sin(v)
            else:
                qp[joint.idx_q] = v
        pin.framesForwardKinematics(model, data, qp)
        out[k] = np.linalg.inv(data.oMf[base].homogeneous) @ data.oMf[tip].homogeneous
    return out


def simulated_panda_log(folder, samples: int) -> Path:
    """``onlinecal simulate`` of a pose device on the Panda from its URDF (to
    panda_link8) into ``folder/log``, the URDF copied beside the setup."""
    r = run_cli("simulate", "--measurement", "pose", "--urdf", str(FIXTURES["panda"][0]),
                "--base-link", "panda_link0", "--tip-link", "panda_link8", "--samples",
                str(samples), "--out", "log", cwd=folder)
    assert r.returncode == 0, r.stderr
    return Path(folder) / "log"
