"""The compiled chain (onlinecal.numerics.chain_kernels) against its
reference models: a URDF chain's frames and error twists against
:class:`onlinecal.model.chain.JointChain` (revolute and prismatic joints,
any axis and origin), a modified-DH arm's against
:class:`onlinecal.model.kinematics.RobotModel`, both at random errors and
configurations, to 1e-12 relative (double-precision round-off of a few
dozen products)."""

import numpy as np
import pytest
from urdf_fixtures import FIXTURES, random_q

import onlinecal as oc
from onlinecal.factors.stereo_workspace import kernel_chain
from onlinecal.model.urdf import read_urdf
from onlinecal.numerics.chain_kernels import chain_frames, link_size, link_twist, tip_rotation


def _kernel(robot, q, e):
    """The kernel's rig frame and its (6, links) error twist matrix."""
    chain, n = kernel_chain(robot), robot.n
    F, twists = np.empty((n + 2, 4, 4)), np.empty((n, 8, 3))
    chain_frames(chain, q, e, np.array(robot.mount), F, twists)
    links = link_size(chain, n)
    delta, lin = np.empty((links, 3)), np.empty((links, 3))
    for c in range(links):
        link_twist(chain, F, twists, n, c, delta, lin, c)
    return F, np.vstack([delta.T, lin.T])


@pytest.mark.parametrize("name", ["panda", "ur5", "panda_finger"])
def test_joint_chain_kernel_is_the_chain(name):
    file, base, tip, packages, _ = FIXTURES[name]
    chain = read_urdf(file, base, tip, packages=packages)
    rng = np.random.default_rng(3)
    mount = oc.RobotModel.from_mdh(alpha=[0.0], a=[0.0]).mount
    mount = np.array(mount)
    mount[:3, 3] = [0.01, -0.02, 0.05]
    chain = chain.with_mount(mount)
    for q in random_q(chain, rng, 5):
        e = rng.normal(0.0, 1e-2, 7 * chain.n)
        F, J = _kernel(chain, q, e)
        T = chain.with_errors(e).fk(q)
        assert np.abs(F[-1] - T).max() < 1e-12 * max(1.0, np.abs(T).max())
        ref = chain.error_jacobian(q, e)
        assert np.abs(J - ref).max() < 1e-12 * np.abs(ref).max()
        tip_link = chain.with_errors(e).frames(q)[chain.n][:3, :3] @ chain.tip[:3, :3]
        assert np.abs(tip_rotation(kernel_chain(chain), F, chain.n) - tip_link).max() < 1e-12


@pytest.mark.parametrize("name", ["paper_arm", "puma560", "panda"])
def test_mdh_kernel_is_the_table(name):
    robot = oc.robots.BUILTIN[name]()
    rng = np.random.default_rng(4)
    for q in rng.uniform(-np.pi, np.pi, (5, robot.n)):
        e = rng.normal(0.0, 1e-2, 4 * robot.n)
        F, J = _kernel(robot, q, e)
        arm = robot.with_errors(e)
        T = arm.fk(q)
        assert np.abs(F[-1] - T).max() < 1e-12 * max(1.0, np.abs(T).max())
        ref = arm.error_jacobian(q)
        assert np.abs(J - ref).max() < 1e-12 * np.abs(ref).max()
