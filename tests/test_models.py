"""Analytic Jacobians of the measurement model, the process model and the
stacked batch Jacobian against central finite differences."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.estimators.batch import stacked_jacobian
from onlinecal.model.config import Scenario
from onlinecal.model.dynamics import MotionLayout, MotionPoint, motion_point
from onlinecal.model.measurement import predict_images
from onlinecal.model.parameters import ParameterSet
from onlinecal.numerics.rotations import exp_so3, left_jacobian, twist_between
from onlinecal_sim import build_world, stream


def test_left_jacobian_definition(rng):
    for _ in range(20):
        phi, e = rng.normal(0, 1, 3), 1e-7 * rng.normal(0, 1, 3)
        lhs = exp_so3(phi + e)
        rhs = exp_so3(left_jacobian(phi) @ e) @ exp_so3(phi)
        assert np.abs(lhs - rhs).max() < 1e-12
    assert np.allclose(left_jacobian(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("robot,mount", [("paper_arm", False), ("puma560", False),
                                         ("puma560", True)])
def test_image_jacobians_match_finite_differences(paper_world, rng, robot, mount):
    """Pose and kinematic-error columns, the latter at a nonzero error (the
    mount rotation's left-Jacobian factor is exercised there)."""
    setup = paper_world.setup
    params = ParameterSet(oc.robots.BUILTIN[robot](), mount=mount)
    e0 = rng.normal(0, 0.02, params.size)
    arm = params.model(e0)
    R = Rotation.random(random_state=3).as_matrix()
    q = rng.uniform(-np.pi, np.pi, arm.n)
    T = arm.fk(q)
    p = T[:3, 3] + 150 * T[:3, 2] + rng.normal(0, 5, 3)       # in front of the rig
    pred = predict_images(arm, setup.rig, setup.object_points, R, p, q,
                          params.jacobian(arm, q, e0))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        up = predict_images(arm, setup.rig, setup.object_points, exp_so3(d[:3]) @ R, p + d[3:], q)
        dn = predict_images(arm, setup.rig, setup.object_points, exp_so3(-d[:3]) @ R,
                            p - d[3:], q)
        fd = (up.uv - dn.uv) / (2 * h)
        assert np.abs(fd - pred.H_pose[..., k]).max() <= 1e-6 * np.abs(pred.H_pose).max()
    for k in range(params.size):
        e = np.zeros(params.size)
        e[k] = h
        fd = (predict_images(params.model(e0 + e), setup.rig, setup.object_points, R, p, q).uv
              - predict_images(params.model(e0 - e), setup.rig, setup.object_points, R, p, q).uv
              ) / (2 * h)
        assert np.abs(fd - pred.H_link[..., k]).max() <= 1e-6 * np.abs(pred.H_link).max()


def test_mount_jacobian_matches_finite_differences(rng):
    arm = oc.robots.panda()
    q = rng.uniform(-np.pi, np.pi, (3, arm.n))
    J = arm.mount_jacobian(q)
    h = 1e-7
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd = (twist_between(arm.with_mount_error(e).fk(q), arm.with_mount_error(-e).fk(q))
              / (2 * h))
        assert np.abs(fd - J[..., k]).max() <= 1e-6 * max(1.0, np.abs(J[..., k]).max())


LAYOUTS = [MotionLayout("static", 0), MotionLayout("constant_rotation", 1),
           MotionLayout("constant_rotation", 2), MotionLayout("constant_precession", 1)]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda L: f"{L.model}-{L.degree}")
def test_process_jacobian_matches_finite_differences(layout, rng):
    R = Rotation.random(random_state=5).as_matrix()
    x = rng.normal(0, 1, layout.dim)
    x[:3] = 0
    if layout.rotating:
        x[layout.omega] *= 0.2
    t, dt = 3.0, 2.5
    Rn, _, F = layout.propagate(R, x, t, dt)
    h = 1e-6
    for k in range(layout.dim):
        d = np.zeros(layout.dim)
        d[k] = h
        out = []
        for sgn in (1, -1):
            Rk = exp_so3(sgn * d[:3]) @ R if k < 3 else R
            xk = x + sgn * d if k >= 3 else x
            Rp, xp, _ = layout.propagate(Rk, xk, t, dt)
            v = xp.copy()
            v[:3] = Rotation.from_matrix(Rp @ Rn.T).as_rotvec()
            out.append(v)
        fd = (out[0] - out[1]) / (2 * h)
        assert np.abs(fd - F[:, k]).max() <= 1e-7 * max(1, np.abs(F[:, k]).max())


def test_propagation_reproduces_the_motion_model(paper_world):
    """Stepping the state reproduces ObjectMotion.pose at every sample."""
    world = build_world(dataclasses.replace(Scenario(), motion_model="constant_precession",
                                            body_rate=0.03))
    m = world.true_motion
    layout = MotionLayout(m.model, 1)
    R, x = motion_point(layout, m)
    t = 0.0
    for dt in [1.0, 0.5, 2.0, 1.5]:
        R, x, _ = layout.propagate(R, x, t, dt)
        t += dt
        pose = m.pose(t)
        assert np.abs(R - pose[:3, :3]).max() < 1e-12
        assert np.abs(x[layout.p] - pose[:3, 3]).max() < 1e-9


def test_stacked_jacobian_matches_finite_differences(paper_world):
    setup = paper_world.setup
    truth = paper_world.truth()
    layout = MotionLayout(setup.motion_model, setup.translation_degree)
    tm = dict(truth["motion"])
    motion = oc.ObjectMotion.create(tm.pop("model"), **tm)
    R, x = motion_point(layout, motion, 2.0)
    ref = MotionPoint(2.0, R, x)
    e = setup.robot.error_vector(truth["link_errors"])
    frames = list(stream(paper_world, samples=5, seed=9))
    _, J = stacked_jacobian(setup, layout, ref, e, frames)
    m = layout.dim
    for k in range(m + e.size):
        h = 1e-6
        res = []
        for sgn in (1, -1):
            Rk, xk, ek = ref.R, ref.x.copy(), e.copy()
            if k < 3:
                d = np.zeros(3)
                d[k] = sgn * h
                Rk = exp_so3(d) @ Rk
            elif k < m:
                xk[k] += sgn * h
            else:
                ek[k - m] += sgn * h
            res.append(stacked_jacobian(setup, layout, MotionPoint(2.0, Rk, xk), ek, frames)[0])
        fd = -(res[0] - res[1]) / (2 * h)
        assert np.linalg.norm(fd - J[:, k]) <= 1e-5 * np.linalg.norm(J[:, k])
