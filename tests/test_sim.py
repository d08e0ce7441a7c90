"""The streaming simulator: visibility, determinism, exact geometry, and a log
whose truth.toml reproduces its samples."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.io.logs import read_log, read_truth
from onlinecal.model.config import Scenario
from onlinecal.numerics.rotations import invert
from onlinecal_sim import build_world, stream
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.scenario import base_gauge


def camera_frames(world, s):
    """Feature points (2, P, 3) in each true camera frame, computed from scratch."""
    pose = world.object_pose(s.t)
    pts = world.setup.object_points @ pose[:3, :3].T + pose[:3, 3]
    T = world.true_robot.fk(s.q)
    rig = world.setup.rig
    out = []
    for cam in (rig.left, rig.right):
        W = invert(T @ cam)
        out.append(pts @ W[:3, :3].T + W[:3, 3])
    return np.array(out)


def test_default_stream_keeps_every_point_visible(paper_world, paper_stream_2000):
    noisy, _ = paper_stream_2000
    assert len(noisy) == 2000
    half = 0.5 * paper_world.scenario.image_width
    for s in noisy:
        Y = camera_frames(paper_world, s)
        assert np.all(Y[..., 2] > 0)
        assert np.all(np.abs(Y[..., :2] / Y[..., 2:3]) <= half)
        assert np.all(np.isfinite(s.uv_left)) and np.all(np.isfinite(s.uv_right))


def test_configuration_changes_widely_every_sample(paper_stream_2000):
    q = np.array([s.q for s in paper_stream_2000[0][:500]])
    step = np.abs(np.angle(np.exp(1j * np.diff(q, axis=0))))
    # independent restarts: the mean joint change per sample is a large
    # fraction of a radian on every joint (uniform on a circle would give pi/2)
    assert np.all(step.mean(axis=0) > 0.5)


def test_noise_free_images_reproject_exactly(paper_world, paper_stream_2000):
    f = paper_world.setup.rig.focal_length
    for s in paper_stream_2000[1][:500]:
        Y = camera_frames(paper_world, s)
        uv = f * Y[..., :2] / Y[..., 2:3]
        assert np.abs(uv[0] - s.uv_left).max() <= 1e-12
        assert np.abs(uv[1] - s.uv_right).max() <= 1e-12


def test_noise_has_the_configured_sigma(paper_world, paper_stream_2000):
    noisy, clean = paper_stream_2000
    r = np.concatenate([np.ravel([a.uv_left - b.uv_left, a.uv_right - b.uv_right])
                        for a, b in zip(noisy, clean)])
    sigma = paper_world.setup.rig.image_sigma
    assert sigma == pytest.approx(0.5 / 512)
    # 32,000 draws: the sample std is within 4 x sqrt(1 / (2 * 32000)) = 1.6%
    assert abs(r.std() / sigma - 1) < 0.016
    assert abs(r.mean()) < 4 * sigma / np.sqrt(r.size)


def test_same_seed_is_bit_identical_other_seed_differs(paper_world):
    a = list(stream(paper_world, samples=30, seed=3))
    b = list(stream(paper_world, samples=30, seed=3))
    c = list(stream(paper_world, samples=30, seed=4))
    for x, y in zip(a, b):
        assert x.t == y.t and np.array_equal(x.q, y.q)
        assert np.array_equal(x.uv_left, y.uv_left) and np.array_equal(x.uv_right, y.uv_right)
    assert not np.array_equal(a[5].q, c[5].q)


def test_base_gauge_is_exact(rng):
    """docs/model.md section 8: the base four errors are one constant transform G."""
    for make in (oc.robots.paper_arm, oc.robots.puma560, oc.robots.panda):
        robot = make()
        e = rng.normal(0, 0.01, 4 * robot.n)
        G = base_gauge(robot, e)
        base_only = np.zeros_like(e)
        n = robot.n
        base_only[[0, n, 2 * n, 3 * n]] = e[[0, n, 2 * n, 3 * n]]
        moved = robot.with_errors(e - base_only)
        for q in rng.uniform(-np.pi, np.pi, (20, n)):
            lhs = robot.with_errors(e).fk(q)
            assert np.abs(lhs - G @ moved.fk(q)).max() <= 1e-12 * robot.reach()


def test_motion_transformed_is_the_same_motion_in_another_frame(paper_world, rng):
    m = paper_world.true_motion
    M = np.eye(4)
    M[:3, :3] = Rotation.random(random_state=1).as_matrix()
    M[:3, 3] = [10, -20, 30]
    t = rng.uniform(0, 500, 20)
    assert np.abs(M @ m.pose(t) - m.transformed(M).pose(t)).max() <= 1e-9


def test_centre0_is_the_axis_point_nearest_the_feature_centroid(paper_world):
    m = paper_world.true_motion
    centroid = m.pose(0.0)[:3, :3] @ paper_world.setup.object_points.mean(0) + m.pose(0.0)[:3, 3]
    assert abs((centroid - m.centre0) @ m.omega) <= 1e-9 * np.linalg.norm(m.omega)


@pytest.fixture(scope="module")
def log_2000(tmp_path_factory):
    out = tmp_path_factory.mktemp("log")
    write_simulated_log(Scenario(samples=2000), out)
    return out


def test_truth_reproduces_samples(log_2000):
    """Projecting truth.toml through setup.toml (nothing else) reproduces the
    images up to noise: chi2/dof within 3% of 1 for N = 2000 (dof = 32,000,
    so the sampling spread is sqrt(2 / 32000) = 0.8%)."""
    log = read_log(log_2000)
    truth = read_truth(log_2000)
    setup = log.setup
    assert [truth["link_errors"][k] for k in ("theta1", "alpha0", "a0", "d1")] == [0.0] * 4
    robot = setup.robot.with_errors(truth["link_errors"])
    tm = dict(truth["motion"])
    motion = oc.ObjectMotion.create(tm.pop("model"), **tm)
    poses = motion.pose(log.t)
    pts = np.einsum("nij,pj->npi", poses[:, :3, :3], setup.object_points) + poses[:, None, :3, 3]
    T = robot.fk(log.q)
    pts_rig = np.einsum("nji,npj->npi", T[:, :3, :3], pts - T[:, None, :3, 3])
    uv = setup.rig.project(pts_rig)
    r = np.concatenate([(uv[0] - log.uv_left).ravel(), (uv[1] - log.uv_right).ravel()])
    chi2_dof = np.mean((r / setup.rig.image_sigma) ** 2)
    assert abs(chi2_dof - 1) <= 0.03, chi2_dof


@pytest.mark.parametrize("changes", [
    dict(motion_model="static"),
    dict(motion_model="constant_precession", body_rate=0.05),
    dict(translation="back_and_forth", velocity=(0.0, 0.0, 2.0), amplitude=40.0),
    dict(robot=dataclasses.replace(Scenario().robot, model="puma560"), position0=(600, 200, 0),
         depth_min=200.0, depth_max=300.0),
])
def test_other_scenarios_stay_visible(changes):
    world = build_world(dataclasses.replace(Scenario(), **changes))
    half = 0.5 * world.scenario.image_width
    for s in stream(world, samples=100):
        Y = camera_frames(world, s)
        assert np.all(Y[..., 2] > 0) and np.all(np.abs(Y[..., :2] / Y[..., 2:3]) <= half)


def test_back_and_forth_log_declares_it_is_not_exact(tmp_path):
    s = dataclasses.replace(Scenario(), translation="back_and_forth", velocity=(0, 0, 2.0),
                            amplitude=40.0, samples=5)
    write_simulated_log(s, tmp_path)
    assert read_log(tmp_path).setup.exact is False
    assert read_truth(tmp_path)["motion"]["translation_profile"] == "back_and_forth"


def test_unreachable_object_is_a_clear_error():
    world = build_world(dataclasses.replace(Scenario(), position0=(5000.0, 0.0, 0.0)))
    with pytest.raises(oc.ConfigError, match=r"\[scenario.schedule\].*position0"):
        next(stream(world, samples=1))
