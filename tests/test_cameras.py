"""Camera models in pixels (onlinecal.model.cameras) against OpenCV's
projectPoints (values and Jacobians) and finite differences."""

import cv2
import numpy as np
import pytest

from onlinecal.errors import SetupError
from onlinecal.model.cameras import Camera, CameraRig
from onlinecal.numerics.rotations import transform

MODELS = {
    "none": [],
    "radtan": [-0.28, 0.07, 1e-3, -5e-4, -0.01],
    "equidistant": [-0.02, 0.01, -0.004, 0.001],
}


def camera(distortion, name="cam"):
    return Camera(name, 640, 480, 610.0, 605.0, 321.5, 239.0, distortion,
                  MODELS[distortion], transform([10.0, -5.0, 2.0], [0.1, 0.0, 0.0, 1.0]
                                                / np.linalg.norm([0.1, 0, 0, 1])))


def points(seed=3, n=40):
    """Points in front of the camera spanning the image and beyond its corners
    (normalised radius up to ~0.9, where the distortions are strongest)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(200.0, 900.0, n)
    return np.column_stack([rng.uniform(-0.7, 0.7, (n, 2)) * z[:, None], z])


def opencv(cam, Y):
    """OpenCV's pixels and d uv / d Y (its Jacobian w.r.t. tvec at rvec = tvec = 0)."""
    zero = np.zeros(3)
    if cam.distortion == "equidistant":
        uv, J = cv2.fisheye.projectPoints(Y[:, None, :], zero, zero, cam.matrix,
                                          cam.coefficients)
        return uv[:, 0], J[:, 11:14].reshape(-1, 2, 3)
    dist = cam.coefficients if cam.coefficients.size else np.zeros(5)
    uv, J = cv2.projectPoints(Y, zero, zero, cam.matrix, dist)
    return uv[:, 0], J[:, 3:6].reshape(-1, 2, 3)


@pytest.mark.parametrize("distortion", list(MODELS))
def test_projection_and_jacobian_match_opencv(distortion):
    # OpenCV computes in float64 too: the difference is rounding, 1e-9 px
    # of pixel values of ~1e3 and a Jacobian of ~1 px per length unit
    cam = camera(distortion)
    Y = points()
    uv, J = cam.project(Y)
    uv_cv, J_cv = opencv(cam, Y)
    np.testing.assert_allclose(uv, uv_cv, atol=1e-9)
    np.testing.assert_allclose(J, J_cv, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("distortion", list(MODELS))
def test_jacobian_matches_finite_differences(distortion):
    # central differences with step h have error O(h^2 |d3 uv|): at h = 1e-3
    # length units and depths >= 200 that is far below 1e-7 px per unit
    cam = camera(distortion)
    Y = points(seed=5)
    _, J = cam.project(Y)
    h = 1e-3
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        num = (cam.project(Y + d)[0] - cam.project(Y - d)[0]) / (2 * h)
        np.testing.assert_allclose(J[..., i], num, atol=1e-7)


def test_equidistant_on_the_optical_axis():
    # at r = 0 the model is the undistorted pinhole: the limit th_d / r -> 1
    cam = camera("equidistant")
    uv, J = cam.project(np.array([[0.0, 0.0, 500.0]]))
    np.testing.assert_allclose(uv[0], [cam.cx, cam.cy])
    np.testing.assert_allclose(J[0], [[cam.fx / 500, 0, 0], [0, cam.fy / 500, 0]])


def test_rig_poses_cameras_in_the_rig_frame():
    left = camera("none", "left")
    right = Camera("right", 640, 480, 610.0, 605.0, 321.5, 239.0, "radtan", MODELS["radtan"],
                   transform([60.0, 0.0, 0.0]))
    rig = CameraRig((left, right), 0.3)
    X = points(seed=7, n=5)
    uv = rig.project(X)
    assert uv.shape == (2, 5, 2)
    for c, cam in enumerate(rig.cameras):
        Y = (X - cam.pose[:3, 3]) @ cam.pose[:3, :3]
        np.testing.assert_allclose(uv[c], cam.project(Y)[0], atol=1e-9)


@pytest.mark.parametrize("kwargs, key", [
    ({"fx": -1.0}, "fx"), ({"distortion": "fisheye"}, "distortion"),
    ({"coefficients": [0.1, 0.2]}, "coefficients"), ({"width": -1}, "width")])
def test_bad_camera_names_the_key(kwargs, key):
    args = dict(name="left", width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0,
                distortion="radtan", coefficients=[0.0] * 5, pose=np.eye(4))
    args.update(kwargs)
    with pytest.raises(SetupError, match=f"camera 'left' {key}"):
        Camera(**args)
