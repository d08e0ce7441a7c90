"""Images -> ``onlinecal track`` -> ``onlinecal calibrate`` on rendered
frames (``onlinecal_sim.images``: 640x480 cameras with a wide-angle radtan
distortion, a cube of AprilTag 36h11 markers, Gaussian blur 0.8 px and
sensor noise of 3 grey levels): the renderer's and the detector's pixel
convention, the corners found and their error against the exact
projections, and the whole path with the cameras inline and from an
OpenCV stereo calibration file (docs/accuracy.md "Corners from images")."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.io.corners import refine_by_edges
from onlinecal.io.logs import dumps_toml, read_log
from onlinecal.io.track import CornerDetector
from onlinecal.model.tables import pose_table
from onlinecal.numerics.rotations import invert, transform
from onlinecal_sim.images import image_world, write_frames
from onlinecal_sim.render import MarkerRenderer
from onlinecal_sim.study import bound, truth_for

FRAMES = 40


def outward(err, exact):
    """Each corner error's component along its marker's outward diagonal."""
    centre = np.repeat(exact.reshape(exact.shape[:-2] + (-1, 4, 2)).mean(-2), 4, axis=-2)
    out = exact - centre
    return np.sum(err * out / np.linalg.norm(out, axis=-1, keepdims=True), axis=-1)


@pytest.mark.parametrize("distortion", ["none", "radtan"])
def test_renderer_and_detector_share_the_pixel_centre_convention(distortion):
    """A marker 60-110 px across, four poses, no blur or noise (8x
    supersampled): the edge refinement's corners are centred on the exact
    projections (mean error and mean outward error below 0.02 px, where a
    half-pixel slip of either convention would show as 0.5 px, or a
    0.5 px scale along the diagonal); the detector's own sub-pixel corners
    sit 0.15 px or more inside (their known bias, the reason the edge
    refinement is the default)."""
    world = image_world(1, distortion=distortion,
                        coefficients=(-0.25, 0.08, 1e-3, -5e-4, 0.0) if distortion == "radtan"
                        else ())
    cam, markers = world.setup.rig.cameras[0], world.setup.markers
    renderer = MarkerRenderer(cam, supersample=8)
    out = {}
    for refinement in ("edges", "subpix"):
        detect = CornerDetector(world.setup, cam, refinement)
        errors, exact = [], []
        for k in range(4):
            turn = Rotation.from_rotvec([0.3 - 0.2 * k, 0.2 * k - 0.3, 0.5 * k]) \
                * Rotation.from_rotvec([np.pi, 0.0, 0.0])         # marker 0 faces the camera
            T = transform([12.0 * k - 20, 8.0 - 6 * k, 150.0 + 30 * k], turn.as_quat())
            uv = cam.project(markers.points()[:4] @ T[:3, :3].T + T[:3, 3])[0]
            found = detect(renderer.render(markers, T))[:4, :2]
            assert np.isfinite(found).all()
            errors.append(found - uv)
            exact.append(uv)
        e, x = np.array(errors), np.array(exact)
        out[refinement] = e.reshape(-1, 2).mean(axis=0), outward(e, x).mean()
    mean, radial = out["edges"]
    assert np.all(np.abs(mean) < 0.02) and abs(radial) < 0.02, out
    assert out["subpix"][1] < -0.15, out


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """FRAMES stereo frames rendered once, tracked with the cameras inline."""
    root = tmp_path_factory.mktemp("images")
    world = image_world(2)
    exact, visible = write_frames(world, root / "frames", FRAMES)
    setup_path = root / "setup.toml"
    data = world.setup.to_dict()
    data["cameras"]["pixel_sigma"] = "auto"
    setup_path.write_text(dumps_toml(data))
    assert main(["track", str(root / "frames"), "--setup", str(setup_path),
                 "--out", str(root / "log")]) == 0
    return world, root, exact, visible, read_log(root / "log")


def test_corners_of_distorted_blurred_noisy_renders(rendered):
    """The corners tracked: at least 90% of the visible ones found, none of
    a marker not visible (the misses are markers seen nearly edge-on).
    Their noise scales are honest: in each group of one scale the RMS
    error over the scale is within a factor 2 of all corners' (where the
    groups' RMS errors span a factor of 30 or more: the scales weigh each
    group by its own noise), and each group's mean outward error is
    within 4 standard errors of none (its RMS over the root of its
    corners: its edge offset removed, where the detector's corners on the
    narrowest markers sit 0.6 of their RMS inside). The widest markers'
    corners have an RMS error below 0.03 px and a mean outward error
    below 0.01 px. The groups, as scale, corners, RMS, RMS over scale and
    outward over RMS, are in the assertion messages."""
    _, _, exact, visible, log = rendered
    found = np.isfinite(log.pixels[..., 0])
    assert found.sum() >= 0.9 * visible.sum() and not (found & ~visible).any(), \
        found.sum() / visible.sum()
    err, scale = (log.pixels - exact)[found], log.pixel_scale[found]
    radial = outward(log.pixels - exact, exact)[found]
    overall = np.sqrt(np.mean(err ** 2 / scale[:, None] ** 2))
    groups = []
    for value in np.unique(scale):
        g = scale == value
        rms = np.sqrt(np.mean(err[g] ** 2))
        groups.append((round(float(value), 3), int(g.sum()), round(float(rms), 4),
                       round(float(rms / value / overall), 2),
                       round(float(radial[g].mean() / rms), 2)))
    assert all(1 / 2 < ratio < 2 and abs(shift) < 4 / np.sqrt(n)
               for _, n, _, ratio, shift in groups), groups
    widest = scale == scale.min()
    assert np.sqrt(np.mean(err[widest] ** 2)) < 0.03 and abs(radial[widest].mean()) < 0.01, \
        groups


def test_the_markers_pose_recovers_markers_the_detector_missed(rendered):
    """The markers the detector missed, looked for again where the pose of
    those it found projects them (``refineDetectedMarkers`` with the cube
    as one board; the sub-pixel refinement, which keeps every marker
    found): on the rendered frames more visible corners are found than by
    the detector alone (docs/accuracy.md has the shares on 200 frames),
    none of a marker not visible, and each marker recovered is the one at
    its place, its corners in their order: of every marker's projected
    corners in each of their four cyclic orders, its own in order are the
    nearest (a marker taken for another, or turned, would be nearer
    another's or another order)."""
    world, root, exact, visible, _ = rendered
    setup = world.setup
    alone, recovered = np.zeros(visible.shape, bool), np.zeros(visible.shape, bool)
    nearest = []
    for c, cam in enumerate(setup.rig.cameras):
        detect, detector = CornerDetector(setup, cam, "subpix"), setup.markers.detector()
        for k in range(FRAMES):
            image = cv2.imread(str(root / "frames" / cam.name / f"{k:05d}.png"),
                               cv2.IMREAD_GRAYSCALE)
            _, ids, _ = detector.detectMarkers(image)
            for i in ([] if ids is None else ids.ravel()):
                alone[k, c, 4 * int(i):4 * int(i) + 4] = True   # cube ids are their places
            found = detect(image)[:, :2].reshape(-1, 4, 2)
            recovered[k, c] = np.isfinite(found[..., 0]).ravel()
            markers = exact[k, c].reshape(-1, 1, 4, 2)
            orders = np.stack([np.roll(markers, -r, axis=2) for r in range(4)], axis=1)
            for m in np.flatnonzero((recovered[k, c] & ~alone[k, c])[::4]):
                cost = np.sum((orders - found[m]) ** 2, axis=(-1, -2)).ravel()
                nearest.append(int(np.argmin(cost)) == 4 * m)
    assert (recovered & visible).sum() > (alone & visible).sum()
    assert not (recovered & ~visible).any() and not (alone & ~recovered).any()
    assert nearest and all(nearest), nearest


def calibrated(world, root, logdir, exact, name):
    """``onlinecal calibrate`` of ``logdir``: its result, the corner noise
    measured (the RMS error per coordinate of every corner of the log,
    against the ``exact`` projections) and each identifiable link error in
    Cramér-Rao bounds at that noise (each corner at it times its scale, as
    the log gives it: the bound of the model the filter runs; the truth in
    its gauge)."""
    out = root / f"{name}.json"
    assert main(["calibrate", str(logdir), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    log = read_log(logdir)
    found = np.isfinite(log.pixels[..., 0])
    sigma = float(np.sqrt(np.mean((log.pixels - exact[:, :log.pixels.shape[1]])[found] ** 2)))
    measured = dataclasses.replace(world, setup=dataclasses.replace(
        log.setup, rig=oc.CameraRig(log.setup.rig.cameras, sigma)))
    p = result["parameters"]
    names = [n for n in p if p[n]["identifiable"]]
    truth = truth_for(measured, [n for n in p if n not in names])
    b = bound(measured, list(log.samples()), truth)
    return result, sigma, np.array([(p[n]["error"] - truth.errors[n]) / b[n] for n in names])


def test_images_to_link_errors_stereo_from_an_opencv_file_and_mono(rendered, tmp_path):
    """The cameras from an OpenCV stereo calibration file (cv2.FileStorage,
    K1 D1 K2 D2 R T as cv2.stereoCalibrate writes them, ``pixel_sigma =
    "auto"``): ``onlinecal track`` finds the same corners as with the
    cameras inline, and ``onlinecal calibrate`` (the noise estimated,
    each corner weighed by its scale) puts every identifiable link error
    within 4 Cramér-Rao bounds at the measured corner noise and their RMS
    within 1.5 bounds, and reports the noise within 30% of the measured
    RMS. The left camera alone (inline, "auto"): every error within 4
    bounds, RMS within 1.8, the noise within 30% (the acceptance of
    docs/accuracy.md)."""
    world, root, exact, _, inline = rendered
    left, right = world.setup.rig.cameras
    X = invert(right.pose) @ left.pose                  # left -> right, as R, T
    fs = cv2.FileStorage(str(tmp_path / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    for key, value in {"K1": left.matrix, "D1": left.coefficients.reshape(1, 5),
                       "K2": right.matrix, "D2": right.coefficients.reshape(1, 5),
                       "R": X[:3, :3], "T": X[:3, 3].reshape(3, 1),
                       "image_width": 640, "image_height": 480}.items():
        fs.write(key, value)
    fs.release()
    data = world.setup.to_dict()
    del data["camera"]
    data["cameras"] = {"file": "stereo.yaml", "pixel_sigma": "auto",
                       "mount": pose_table(left.pose)}
    (tmp_path / "setup.toml").write_text(dumps_toml(data))
    assert main(["track", str(root / "frames"), "--setup", str(tmp_path / "setup.toml"),
                 "--out", str(tmp_path / "log")]) == 0
    log = read_log(tmp_path / "log")
    assert [c.name for c in log.setup.rig.cameras] == ["left", "right"]
    assert np.array_equal(log.pixels, inline.pixels, equal_nan=True)
    result, sigma, ratio = calibrated(world, tmp_path, tmp_path / "log", exact, "stereo")
    assert np.all(np.abs(ratio) < 4) and np.sqrt(np.mean(ratio ** 2)) <= 1.5, ratio
    assert abs(result["noise"]["pixel_sigma"] / sigma - 1) < 0.3, (result["noise"], sigma)

    mono = dict(world.setup.to_dict(), cameras={"pixel_sigma": "auto"})
    mono["camera"] = mono["camera"][:1]
    (tmp_path / "mono.toml").write_text(dumps_toml(mono))
    assert main(["track", str(root / "frames"), "--setup", str(tmp_path / "mono.toml"),
                 "--out", str(tmp_path / "mono")]) == 0
    result, sigma, ratio = calibrated(world, tmp_path, tmp_path / "mono", exact, "mono")
    assert np.all(np.abs(ratio) < 4) and np.sqrt(np.mean(ratio ** 2)) <= 1.8, ratio
    assert abs(result["noise"]["pixel_sigma"] / sigma - 1) < 0.3, (result["noise"], sigma)


def test_a_flat_profile_gives_no_edge():
    """A 25-px marker over a blank image (a border cell of 3 px: the slope
    centroid, with zero slope under every profile): no corners, and no
    floating-point warning."""
    world = image_world(1, distortion="none", coefficients=())
    quad = np.array([[300.0, 200.0], [325.0, 200.0], [325.0, 225.0], [300.0, 225.0]])
    assert refine_by_edges(np.full((480, 640), 200, np.float32), quad,
                           world.setup.rig.cameras[0], 8) is None
