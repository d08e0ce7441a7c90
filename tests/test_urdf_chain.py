"""The serial-chain model: forward kinematics against an elementary
composition and the modified-DH model, the per-joint error Jacobian against
finite differences (at zero and at non-zero errors), the calibrated chain,
rpy extraction and joint-limit reports."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.io.urdf import robot_urdf
from onlinecal.model.chain import JointChain, rpy_matrix, rpy_nearest
from onlinecal.model.urdf import chain_from_text
from onlinecal.numerics.rotations import twist_between

ROBOTS = {"paper_arm": oc.robots.paper_arm, "puma560": oc.robots.puma560,
          "panda": oc.robots.panda}


def random_pose(rng, scale):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.normal(0, scale, 3)
    return T


def random_chain(rng, n, scale=0.4):
    """Random origins and axes; revolute, continuous and prismatic joints."""
    kinds = tuple(rng.choice(["revolute", "continuous", "prismatic"], n))
    return JointChain.build([f"j{i}" for i in range(n)], kinds,
                            [random_pose(rng, scale) for _ in range(n)],
                            rng.normal(size=(n, 3)), (-np.ones(n), np.ones(n)),
                            tip=random_pose(rng, scale), mount=random_pose(rng, scale))


def elementary_fk(chain, q, errors=None):
    """``prod origin_i Trans Rz Ry Rx M(q_i + offset_i)`` from scipy rotations."""
    e = np.zeros((chain.n, 7)) if errors is None else np.reshape(errors, (chain.n, 7))
    T = np.eye(4)
    for i in range(chain.n):
        C = np.eye(4)
        C[:3, :3] = Rotation.from_euler("ZYX", e[i, [5, 4, 3]]).as_matrix()
        C[:3, 3] = e[i, :3]
        M = np.eye(4)
        angle = q[i] + e[i, 6]
        if chain.kinds[i] == "prismatic":
            M[:3, 3] = chain.axes[i] * angle
        else:
            M[:3, :3] = Rotation.from_rotvec(chain.axes[i] * angle).as_matrix()
        T = T @ chain.origins[i] @ C @ M
    return T @ chain.tip @ chain.mount


def fd_jacobian(chain, q, errors, h=1e-6):
    """Central differences of the rig frame's left twist per error parameter."""
    cols = []
    T0 = chain.with_errors(errors).fk(q)
    for k in range(7 * chain.n):
        step = np.zeros(7 * chain.n)
        step[k] = h
        Tp, Tm = chain.with_errors(errors + step).fk(q), chain.with_errors(errors - step).fk(q)
        cols.append((twist_between(Tp, T0) - twist_between(Tm, T0)) / (2 * h))
    return np.stack(cols, axis=-1)


def fk_close(A, B, reach):
    """Rotation entries to 1e-12, translations to 1e-12 of the reach."""
    assert np.abs(A[..., :3, :3] - B[..., :3, :3]).max() <= 1e-12
    assert np.abs(A[..., :3, 3] - B[..., :3, 3]).max() <= 1e-12 * reach


@pytest.mark.parametrize("name", ROBOTS)
def test_mdh_chain_fk_equals_the_robot_model(rng, name):
    robot = ROBOTS[name]()
    chain = JointChain.from_robot(robot)
    Q = rng.uniform(-np.pi, np.pi, (200, robot.n))
    fk_close(chain.fk(Q), robot.fk(Q), robot.reach())
    assert chain.names == tuple(f"joint{i + 1}" for i in range(robot.n))


@pytest.mark.parametrize("name", ROBOTS)
def test_mdh_arm_written_as_urdf_reads_back_to_the_same_fk(rng, name):
    """``--urdf``'s fresh MDH chain, read back both with the rig as tip_link
    and with the mount given apart, is the arm of RobotModel.fk."""
    robot = ROBOTS[name]()
    text = robot_urdf(robot)
    Q = rng.uniform(-np.pi, np.pi, (200, robot.n))
    to_rig = chain_from_text(text, "base", "rig")
    fk_close(to_rig.fk(Q), robot.fk(Q), robot.reach())
    to_flange = chain_from_text(text, "base", f"link{robot.n}", mount=robot.mount)
    fk_close(to_flange.fk(Q), robot.fk(Q), robot.reach())
    assert to_rig.kinds == ("continuous",) * robot.n


@pytest.mark.parametrize("name", ROBOTS)
def test_offset_and_z_columns_are_the_mdh_theta_and_d_columns(rng, name):
    """An MDH joint's zero offset turns about z_i and its origin's z is d_i's
    direction, so those columns equal RobotModel.error_jacobian's."""
    robot = ROBOTS[name]()
    chain = JointChain.from_robot(robot)
    Q = rng.uniform(-np.pi, np.pi, (20, robot.n))
    J, Jm = chain.error_jacobian(Q), robot.error_jacobian(Q)
    n = robot.n
    np.testing.assert_allclose(J[..., 6::7], Jm[..., :n], atol=1e-12 * robot.reach())
    np.testing.assert_allclose(J[..., 2::7], Jm[..., 3 * n:], atol=1e-15)


def test_fk_equals_an_elementary_composition(rng):
    for n in (1, 3, 7):
        chain = random_chain(rng, n)
        e = rng.normal(0, 0.1, 7 * n)
        for q in rng.uniform(-1, 1, (20, n)):
            np.testing.assert_allclose(chain.fk(q), elementary_fk(chain, q), atol=1e-14)
            np.testing.assert_allclose(chain.with_errors(e).fk(q), elementary_fk(chain, q, e),
                                       atol=1e-14)


@pytest.mark.parametrize("at_errors", [False, True])
def test_error_jacobian_matches_finite_differences(rng, at_errors):
    """Central differences (h = 1e-6: truncation ~1e-12 of the column) agree
    with the analytic columns to 1e-6 relative, at zero and at 0.1-sized errors."""
    for n in (1, 4, 7):
        chain = random_chain(rng, n)
        e = rng.normal(0, 0.1, 7 * n) if at_errors else np.zeros(7 * n)
        Q = rng.uniform(-1, 1, (5, n))
        batch = chain.error_jacobian(Q, e)
        assert batch.shape == (5, 6, 7 * n)
        for q, Jb in zip(Q, batch):
            J = chain.error_jacobian(q, e)
            np.testing.assert_allclose(J, Jb, rtol=0, atol=1e-15)
            Jfd = fd_jacobian(chain, q, e)
            scale = np.linalg.norm(Jfd, axis=0)
            assert scale.min() > 0.1
            assert (np.linalg.norm(J - Jfd, axis=0) / scale).max() <= 1e-6


def test_mount_jacobian_matches_finite_differences(rng):
    """Mount errors live in the tip link; for an MDH arm (tip = identity)
    the columns are RobotModel.mount_jacobian's."""
    chain = random_chain(rng, 5)
    h = 1e-6
    for q in rng.uniform(-1, 1, (5, 5)):
        T0 = chain.fk(q)
        cols = []
        for k in range(6):
            step = np.zeros(6)
            step[k] = h
            cols.append((twist_between(chain.with_mount_error(step).fk(q), T0)
                         - twist_between(chain.with_mount_error(-step).fk(q), T0)) / (2 * h))
        Jfd = np.stack(cols, axis=-1)
        J = chain.mount_jacobian(q)
        assert (np.linalg.norm(J - Jfd, axis=0) / np.linalg.norm(Jfd, axis=0)).max() <= 1e-6
    robot = oc.robots.puma560()
    Q = rng.uniform(-np.pi, np.pi, (10, 6))
    np.testing.assert_allclose(JointChain.from_robot(robot).mount_jacobian(Q),
                               robot.mount_jacobian(Q), atol=1e-12 * robot.reach())


def test_error_jacobian_takes_an_error_dict(rng):
    chain = random_chain(rng, 3)
    e = {"j1.yaw": 0.2, "j2.offset": -0.3, "j0.x": 0.1}
    q = rng.uniform(-1, 1, 3)
    np.testing.assert_array_equal(chain.error_jacobian(q, e),
                                  chain.error_jacobian(q, chain.error_vector(e)))
    with pytest.raises(oc.SetupError, match=r"unknown parameter\(s\) \['j9.x'\]"):
        chain.error_vector({"j9.x": 1.0})
    with pytest.raises(oc.SetupError, match="expected 21 values"):
        chain.with_errors(np.zeros(4))


def test_parameter_names_follow_the_contract(rng):
    chain = random_chain(rng, 2)
    assert chain.parameter_names == ("j0.x", "j0.y", "j0.z", "j0.roll", "j0.pitch", "j0.yaw",
                                     "j0.offset", "j1.x", "j1.y", "j1.z", "j1.roll",
                                     "j1.pitch", "j1.yaw", "j1.offset")


def test_corrections_fold_the_offset_into_the_origin(rng):
    """``origin corrections`` at ``q`` is the chain with ``q + offset``."""
    chain = random_chain(rng, 4)
    e = rng.normal(0, 0.2, 28)
    q = rng.uniform(-1, 1, 4)
    calibrated = chain.with_errors(e)
    assert np.abs(calibrated.origins - chain.origins @ chain.corrections(e)).max() == 0
    np.testing.assert_allclose(calibrated.fk(q), elementary_fk(chain, q, e), atol=1e-14)
    assert calibrated.names == chain.names and calibrated.tip_link == chain.tip_link


def test_rpy_matrix_is_urdfs_fixed_axis_convention(rng):
    rpy = rng.uniform(-3, 3, (50, 3))
    np.testing.assert_allclose(rpy_matrix(rpy), Rotation.from_euler("xyz", rpy).as_matrix(),
                               atol=1e-15)


def test_rpy_nearest_reproduces_the_rotation_on_the_nearest_branch(rng):
    for _ in range(200):
        near = rng.uniform(-4, 4, 3)
        R = rpy_matrix(near + rng.normal(0, 0.05, 3))
        rpy = rpy_nearest(R, near)
        np.testing.assert_allclose(rpy_matrix(rpy), R, atol=1e-14)
        other = rpy + [np.pi, np.pi - 2 * rpy[1], np.pi]       # the second branch
        other += 2 * np.pi * np.round((near - other) / (2 * np.pi))
        assert np.linalg.norm(rpy - near) <= np.linalg.norm(other - near)
        assert np.linalg.norm(rpy - near) < 0.2                 # no 2 pi jump


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2, 1.57079632679])
def test_rpy_nearest_at_and_near_gimbal_lock(rng, pitch):
    """At pitch +-pi/2 only roll -+ yaw is defined: the rotation is still
    reproduced exactly; exactly at lock the near roll is kept."""
    for _ in range(20):
        near = np.array([rng.uniform(-1, 1), pitch, rng.uniform(-1, 1)])
        for tilt in (0.0, 1e-9, 1e-3):
            R = Rotation.from_rotvec(rng.normal(0, tilt, 3)).as_matrix() @ rpy_matrix(near)
            rpy = rpy_nearest(R, near)
            np.testing.assert_allclose(rpy_matrix(rpy), R, atol=1e-14)
    locked = rpy_nearest(rpy_matrix([0.3, np.pi / 2, 0.1]), [0.25, np.pi / 2, 0.0])
    assert locked[0] == 0.25


def test_limit_violations_count_rows_and_name_the_worst_joint():
    chain = JointChain.build(["a", "b", "c"], ["revolute", "prismatic", "continuous"],
                             np.tile(np.eye(4), (3, 1, 1)), np.eye(3), ([-1, 0, -1], [1, 0.5, 1]))
    assert chain.lower[2] == -np.inf and chain.upper[2] == np.inf
    q = np.array([[0.0, 0.1, 50.0], [1.2, 0.1, 0.0], [0.0, 0.9, 0.0], [-1.05, 0.0, 0.0]])
    report = chain.limit_violations(q)
    assert (report.count, report.rows, report.worst, report.row) == (3, 4, "b", 2)
    assert report.excess == pytest.approx(0.4)
    assert "3 of 4 joint rows outside the limits; worst: b by 0.4 at row 2" == str(report)
    assert chain.limit_violations(q, tolerance=0.3).count == 1
    inside = chain.limit_violations(q[:1])
    assert inside.count == 0 and inside.worst is None and "inside" in str(inside)


@pytest.mark.parametrize("change, match", [
    (dict(axes=np.zeros((2, 3))), "joint a: the axis must not be zero"),
    (dict(limits=([2, 0], [1, 1])), "joint a: lower limit 2.0 is above the upper limit 1.0"),
    (dict(names=["a", "a"]), "distinct joint names"),
    (dict(kinds=["revolute", "floating"]), "type 'floating' is not one of"),
])
def test_bad_chains_name_the_joint(change, match):
    args = dict(names=["a", "b"], kinds=["revolute", "prismatic"],
                origins=np.tile(np.eye(4), (2, 1, 1)), axes=np.eye(3)[:2],
                limits=([-1, 0], [1, 1]))
    args.update(change)
    with pytest.raises(oc.SetupError, match=match):
        JointChain.build(**args)


def test_shapes_and_read_only_arrays(rng):
    chain = random_chain(rng, 3)
    assert chain.fk(np.zeros(3)).shape == (4, 4)
    assert chain.frames(np.zeros((5, 3))).shape == (5, 5, 4, 4)
    assert chain.error_jacobian(np.zeros(3)).shape == (6, 21)
    with pytest.raises(ValueError, match=r"q: expected shape \(3,\)"):
        chain.fk(np.zeros(4))
    with pytest.raises(ValueError):
        chain.origins[0, 0, 0] = 2.0
    np.testing.assert_allclose(chain.frames(np.zeros(3))[-1], chain.fk(np.zeros(3)))
    np.testing.assert_allclose(np.linalg.norm(chain.axes, axis=1), 1.0)
