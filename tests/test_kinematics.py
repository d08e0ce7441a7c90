"""Kinematics: fk against independent compositions and roboticstoolbox, and
the analytic differential error model against finite differences."""

import warnings

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.numerics.rotations import twist_between

ROBOTS = {"paper_arm": oc.robots.paper_arm, "puma560": oc.robots.puma560,
          "panda": oc.robots.panda}


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def tx(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def tz(z):
    T = np.eye(4)
    T[2, 3] = z
    return T


def elementary_fk(robot, q):
    T = np.eye(4)
    for i in range(robot.n):
        T = T @ rx(robot.alpha[i]) @ tx(robot.a[i]) @ rz(q[i] + robot.theta_offset[i]) \
            @ tz(robot.d[i])
    return T @ robot.mount


def random_mount(rng, scale):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.normal(0, scale, 3)
    return T


def random_table(rng, n, special=True):
    """A random modified-DH arm; with ``special`` some twists are exactly 0 or +-90 deg."""
    alpha = rng.uniform(-np.pi, np.pi, n)
    if special:
        picks = rng.integers(0, 4, n)
        alpha = np.where(picks == 0, 0.0, np.where(picks == 1, np.pi / 2,
                                                  np.where(picks == 2, -np.pi / 2, alpha)))
    return oc.RobotModel.from_mdh(alpha=alpha, a=rng.uniform(-500, 500, n),
                                  theta_offset=rng.uniform(-np.pi, np.pi, n),
                                  d=rng.uniform(-300, 300, n), mount=random_mount(rng, 100))


def test_parameter_names_follow_product_order():
    assert oc.robots.paper_arm().parameter_names == (
        "theta1", "theta2", "theta3", "alpha0", "alpha1", "alpha2",
        "a0", "a1", "a2", "d1", "d2", "d3")


@pytest.mark.parametrize("n", [1, 3, 6, 7])
def test_fk_equals_elementary_composition(rng, n):
    for _ in range(20):
        robot = random_table(rng, n)
        Q = rng.uniform(-np.pi, np.pi, (10, n))
        batch = robot.fk(Q)
        for q, T in zip(Q, batch):
            ref = elementary_fk(robot, q)
            tol = 1e-12 * robot.reach()
            assert np.abs(robot.fk(q) - ref).max() <= tol
            assert np.abs(T - ref).max() <= tol


def test_fk_builtins_equal_elementary_composition(rng):
    for make in ROBOTS.values():
        robot = make()
        for q in rng.uniform(-np.pi, np.pi, (50, robot.n)):
            assert np.abs(robot.fk(q) - elementary_fk(robot, q)).max() <= 1e-12 * robot.reach()


@pytest.fixture(scope="module")
def rtb():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import roboticstoolbox
    return roboticstoolbox


def rtb_mdh(rtb, robot):
    from spatialmath import SE3
    links = [rtb.RevoluteMDH(a=robot.a[i], alpha=robot.alpha[i], d=robot.d[i],
                             offset=robot.theta_offset[i]) for i in range(robot.n)]
    return rtb.DHRobot(links, tool=SE3(robot.mount, check=False))


def test_fk_matches_roboticstoolbox_panda(rtb, rng):
    ref = rtb.models.DH.Panda()
    # rtb puts Franka's flange offset into d7 and the hand into `tool`; ours
    # keeps d7 = 0 with the flange in the mount, so mount the same hand.
    robot = oc.robots.panda(rig_on_flange=ref.tool.A)
    flange_d7 = oc.robots.panda().d.copy()
    assert flange_d7[6] == 0.0 and ref.links[6].d == pytest.approx(0.107)
    for q in rng.uniform(-np.pi, np.pi, (100, 7)):
        assert np.abs(robot.fk(q) - ref.fkine(q).A).max() <= 1e-9


@pytest.mark.parametrize("case", ["puma560", "random"])
def test_fk_matches_roboticstoolbox_mdh(rtb, rng, case):
    robots = [oc.robots.puma560()] if case == "puma560" else \
        [random_table(rng, n) for n in (2, 3, 5, 6, 7)]
    for robot in robots:
        ref = rtb_mdh(rtb, robot)
        for q in rng.uniform(-np.pi, np.pi, (100 // len(robots), robot.n)):
            assert np.abs(robot.fk(q) - ref.fkine(q).A).max() <= 1e-9


def fd_error_jacobian(robot, q, h=1e-5):
    p0 = np.zeros(4 * robot.n)
    cols = []
    for k in range(4 * robot.n):
        e = p0.copy()
        e[k] = h
        Tp, Tm = robot.with_errors(e).fk(q), robot.with_errors(-e).fk(q)
        T0 = robot.fk(q)
        cols.append((twist_between(Tp, T0) - twist_between(Tm, T0)) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("name", list(ROBOTS))
def test_error_jacobian_matches_finite_differences(rng, name):
    robot = ROBOTS[name]()
    Q = rng.uniform(-np.pi, np.pi, (100, robot.n))
    batch = robot.error_jacobian(Q)
    assert batch.shape == (100, 6, 4 * robot.n)
    for q, Jb in zip(Q, batch):
        J = robot.error_jacobian(q)
        assert np.array_equal(J, Jb)
        Jfd = fd_error_jacobian(robot, q)
        scale = np.maximum(np.linalg.norm(Jfd, axis=0), 1e-300)
        assert (np.linalg.norm(J - Jfd, axis=0) / scale).max() <= 1e-6


def test_error_jacobian_random_tables(rng):
    for n in (2, 4, 6):
        robot = random_table(rng, n)
        for q in rng.uniform(-np.pi, np.pi, (5, n)):
            J, Jfd = robot.error_jacobian(q), fd_error_jacobian(robot, q)
            assert (np.linalg.norm(J - Jfd, axis=0) / np.linalg.norm(Jfd, axis=0)).max() <= 1e-6


def test_batch_shapes_and_shape_errors():
    robot = oc.robots.paper_arm()
    assert robot.fk(np.zeros(3)).shape == (4, 4)
    assert robot.fk(np.zeros((5, 3))).shape == (5, 4, 4)
    with pytest.raises(ValueError, match=r"q: expected shape \(3,\)"):
        robot.fk(np.zeros(4))


@pytest.mark.parametrize("kwargs, field", [
    (dict(alpha=[0, 1, 2], a=[1, 2]), "robot.a"),
    (dict(alpha=[0, 1], a=[1, 2], d=[0, 0, 0]), "robot.d"),
    (dict(alpha=[0, np.nan], a=[1, 2]), "robot.alpha"),
    (dict(alpha=[0, 1], a=[1, np.inf]), "robot.a"),
    (dict(alpha=[0, 1], a=[1, 2], theta_offset=[0, 0, 1]), "robot.theta_offset"),
    (dict(alpha=[0, 1], a=[1, 2], mount=np.diag([1, 1, 2, 1.0])), "robot.mount"),
])
def test_bad_dh_table_names_the_field(kwargs, field):
    with pytest.raises(oc.SetupError, match=field.replace(".", r"\.")):
        oc.RobotModel.from_mdh(**kwargs)


def test_model_is_immutable():
    robot = oc.robots.paper_arm()
    with pytest.raises(ValueError):
        robot.a[0] = 1.0


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 3.1, np.pi - 1e-9, np.pi])
def test_log_so3_inverts_exp_so3(rng, angle):
    """``log_so3`` (the early window's deviations) against scipy's rotation
    vector, down to the series branch and up to the half turn, where the
    vector's sign is free (both signs name one rotation)."""
    from scipy.spatial.transform import Rotation

    from onlinecal.numerics.rotations import exp_so3, log_so3
    for _ in range(20):
        v = rng.standard_normal(3)
        v *= angle / np.linalg.norm(v)
        got, want = log_so3(exp_so3(v)), Rotation.from_rotvec(v).as_rotvec()
        err = np.abs(got - want).max()
        if angle > 3:
            err = min(err, np.abs(got + want).max())
        assert err < 1e-12 * max(1.0, angle), (got, want)


def test_batched_exp_and_log_so3_equal_scipy(rng):
    """The batched ``exp_so3``/``log_so3`` (one compiled call for (..., 3)
    vectors or (..., 3, 3) matrices) against scipy's rotations, with the
    shape kept: 2,000 rotations, angles in (0, pi)."""
    from scipy.spatial.transform import Rotation

    from onlinecal.numerics.rotations import exp_so3, log_so3
    v = rng.standard_normal((4, 500, 3))
    v *= (rng.uniform(0.0, np.pi, (4, 500)) / np.linalg.norm(v, axis=-1))[..., None]
    R = exp_so3(v)
    assert R.shape == (4, 500, 3, 3)
    assert np.abs(R - Rotation.from_rotvec(v.reshape(-1, 3)).as_matrix().reshape(R.shape)).max() \
        < 1e-14
    assert log_so3(R).shape == v.shape and np.abs(log_so3(R) - v).max() < 1e-12
    assert exp_so3(np.zeros((0, 3))).shape == (0, 3, 3)
