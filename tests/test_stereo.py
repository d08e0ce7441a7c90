"""Stereo projection, triangulation and pose reconstruction with its covariance."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.numerics.rotations import invert, transform, twist_between


@pytest.fixture
def rig():
    return oc.StereoRig(1.0, transform([-25, 0, 0]), transform([25, 0, 0]), 1e-3)


@pytest.fixture
def toed_rig():
    """Cameras toed in by 5 deg, with an offset in y: a non-trivial geometry."""
    ql = Rotation.from_euler("y", 5, degrees=True).as_quat()
    qr = Rotation.from_euler("yx", [-5, 1], degrees=True).as_quat()
    return oc.StereoRig(1.2, transform([-30, 1, 0], ql), transform([25, -2, 3], qr), 1e-3)


def random_points(rng, P=6):
    return np.column_stack([rng.uniform(-30, 30, P), rng.uniform(-30, 30, P),
                            rng.uniform(100, 200, P)])


def test_projection_follows_pinhole_convention(rig):
    X = np.array([[10.0, -4.0, 100.0]])
    uv = rig.project(X)
    assert np.allclose(uv[0], [[(10 + 25) / 100, -4 / 100]], atol=0, rtol=1e-15)
    assert np.allclose(uv[1], [[(10 - 25) / 100, -4 / 100]], atol=0, rtol=1e-15)


@pytest.mark.parametrize("which", ["rig", "toed_rig"])
def test_triangulation_matches_opencv_noise_free(request, rng, which):
    import cv2
    rig = request.getfixturevalue(which)
    for _ in range(20):
        X = random_points(rng)
        uvl, uvr = rig.project(X)
        mine, _ = rig.triangulate(uvl, uvr)
        K = np.diag([rig.focal_length, rig.focal_length, 1.0])
        Pl = K @ invert(rig.left)[:3]
        Pr = K @ invert(rig.right)[:3]
        H = cv2.triangulatePoints(Pl, Pr, uvl.T.copy(), uvr.T.copy())
        theirs = (H[:3] / H[3]).T
        assert np.abs(mine - X).max() <= 1e-9
        assert np.abs(mine - theirs).max() <= 1e-9


def test_triangulation_jacobian_matches_finite_differences(toed_rig, rng):
    X = random_points(rng, 4)
    uv = toed_rig.project(X) + 1e-3 * rng.standard_normal((2, 4, 2))  # off the exact fit
    _, J = toed_rig.triangulate(uv[0], uv[1])
    h = 1e-7
    for k, (cam, coord) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        up, um = uv.copy(), uv.copy()
        up[cam, :, coord] += h
        um[cam, :, coord] -= h
        fd = (toed_rig.triangulate(*up)[0] - toed_rig.triangulate(*um)[0]) / (2 * h)
        assert np.abs(fd - J[:, :, k]).max() <= 1e-5 * np.abs(J[:, :, k]).max()


def test_triangulation_marks_unseen_points(rig, rng):
    X = random_points(rng, 5)
    uvl, uvr = rig.project(X)
    uvl[1] = np.nan
    uvr[3, 0] = np.inf
    P, J = rig.triangulate(uvl, uvr)
    assert np.isnan(P[[1, 3]]).all() and np.isfinite(P[[0, 2, 4]]).all()
    assert np.isnan(J[[1, 3]]).all()


def test_reconstruction_nees_matches_propagated_covariance(paper_world, paper_stream_2000):
    """Mean NEES of the reconstructed pose over 2,000 noisy frames of the
    default scenario is within 5% of its 6 dof: the spread of a mean of
    2,000 chi2(6) draws is sqrt(12 / 2000) / 6 = 1.3%, and docs/model.md puts the
    first-order linearisation error near 2% at this noise."""
    setup = paper_world.setup
    noisy, _ = paper_stream_2000
    nees = []
    for s in noisy:
        m = oc.reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right)
        assert m.ok
        true_pose = invert(paper_world.true_robot.fk(s.q)) @ paper_world.object_pose(s.t)
        e = twist_between(m.pose, true_pose)
        nees.append(e @ np.linalg.solve(m.cov, e))
        assert np.all(np.linalg.eigvalsh(m.cov) > 0)
    mean = np.mean(nees)
    assert abs(mean / 6 - 1) <= 0.05, mean


def test_reconstruction_is_exact_without_noise(paper_world, paper_stream_2000):
    setup = paper_world.setup
    _, clean = paper_stream_2000
    for s in clean[:200]:
        m = oc.reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right)
        true_pose = invert(paper_world.true_robot.fk(s.q)) @ paper_world.object_pose(s.t)
        assert np.abs(m.pose - true_pose).max() <= 1e-9


def _frame(rig, rng, P=4):
    pts = np.array([[5, 5, 5], [5, -5, -5], [-5, 5, -5], [-5, -5, 5.0]])[:P]
    pose = transform([3, -2, 150], Rotation.random(random_state=7).as_quat())
    X = pts @ pose[:3, :3].T + pose[:3, 3]
    uvl, uvr = rig.project(X)
    return pts, uvl, uvr


def test_reconstruction_rejects_too_few_points(rig, rng):
    pts, uvl, uvr = _frame(rig, rng)
    uvl[0] = np.nan
    m = oc.reconstruct_pose(rig, pts, uvl, uvr)
    assert m.ok and m.seen.tolist() == [False, True, True, True]
    uvr[1] = np.nan
    m = oc.reconstruct_pose(rig, pts, uvl, uvr)
    assert not m.ok and m.reason == "too_few_points" and m.pose is None


def test_reconstruction_rejects_collinear_points(rig):
    pts = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [5, -5, 0.0]])
    X = pts + [0, 0, 150]
    uvl, uvr = rig.project(X)
    uvl[3] = np.nan
    m = oc.reconstruct_pose(rig, pts, uvl, uvr)
    assert not m.ok and m.reason == "too_few_points"


def test_reconstruction_rejects_points_behind_camera(rig):
    pts = np.array([[5, 5, 5], [5, -5, -5], [-5, 5, -5], [-5, -5, 5.0]])
    X = pts + [0, 0, -150]
    uvl, uvr = rig.project(X)
    m = oc.reconstruct_pose(rig, pts, uvl, uvr)
    assert not m.ok and m.reason == "behind_camera"


@pytest.mark.parametrize("kwargs, field", [
    (dict(focal_length=-1.0), "stereo.focal_length"),
    (dict(image_sigma=-1e-3), "stereo.image_sigma"),
    (dict(image_sigma=np.nan), "stereo.image_sigma"),
    (dict(right=transform([-25, 0, 0])), "zero baseline"),
])
def test_bad_rig_names_the_field(kwargs, field):
    args = dict(focal_length=1.0, left=transform([-25, 0, 0]), right=transform([25, 0, 0]),
                image_sigma=1e-3)
    args.update(kwargs)
    with pytest.raises(oc.SetupError, match=field):
        oc.StereoRig(**args)
