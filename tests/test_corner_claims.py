"""What ``onlinecal track`` claims about its corners (each corner's noise
``pixel_sigma x pixel_scale``, :mod:`onlinecal.io.corner_noise`) holds on
images of two renderers that share only the scene: ``onlinecal_sim.render``
and the independent ``onlinecal_sim.render_independent`` (its own lens
model, anti-aliasing, print, light, optics and sensor; docs/accuracy.md
"Corners from images")."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from onlinecal.io.logs import read_log
from onlinecal.io.track import track
from onlinecal.numerics.rotations import transform
from onlinecal_sim.images import image_world, write_frames
from onlinecal_sim.render_independent import distort, project_corners, undistort

FRAMES = 45


def test_the_independent_projection_is_opencvs():
    """The independent renderer's projection of marker corners through the
    radtan lens equals ``cv2.projectPoints`` and the model's camera to
    1e-9 px (both double precision: a slip in a coefficient's term shows
    as 1e-3 px or more), and its lens inversion returns the normalised
    coordinates it started from to 1e-12."""
    world = image_world(1)
    cam, markers = world.setup.rig.cameras[0], world.setup.markers
    rng = np.random.default_rng(3)
    for _ in range(5):
        T = transform(rng.uniform(-30, 30, 3) + [0, 0, 150],
                      Rotation.random(random_state=rng).as_quat())
        ours = project_corners(cam, markers, T)
        X = markers.points()
        cv, _ = cv2.projectPoints(X, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.matrix,
                                  cam.coefficients)
        assert np.max(np.abs(ours - cv.reshape(-1, 2))) < 1e-9
        assert np.max(np.abs(ours - cam.project(X @ T[:3, :3].T + T[:3, 3])[0])) < 1e-9
    ab = rng.uniform(-0.6, 0.6, (200, 2))
    assert np.max(np.abs(undistort(cam, distort(cam, ab)) - ab)) < 1e-12


@pytest.mark.parametrize("renderer", ["ours", "independent"])
def test_corner_claims_hold_on_both_renderers(renderer, tmp_path):
    """45 frames of the left camera (seed 0), tracked: every corner's
    error against its exact projection over the noise the log claims for
    it (``pixel_scale`` times the RMS error of all, the noise a user
    states) has an RMS per coordinate in [0.8, 1.2] (the acceptance of
    docs/accuracy.md; were every coordinate normal at its claim, the RMS
    over the 500-800 coordinates would lie within +-0.1 of 1 at 99.9%,
    from chi2(n) / n), and no corner lies beyond 10 of its claimed
    sigmas (a chance of 2e-22 for a normal corner: the blunders are
    dropped before the log)."""
    world = image_world(1)
    exact, _ = write_frames(world, tmp_path / "frames", FRAMES, renderer=renderer)
    track(tmp_path / "frames", world.setup, tmp_path / "log")
    log = read_log(tmp_path / "log")
    found = np.isfinite(log.pixels[..., 0])
    err = (log.pixels - exact)[found]
    claim = np.sqrt(np.mean(err ** 2)) * log.pixel_scale[found]
    z = err / claim[:, None]
    assert found.sum() > 250, found.sum()
    assert 0.8 <= np.sqrt(np.mean(z ** 2)) <= 1.2, np.sqrt(np.mean(z ** 2))
    assert np.max(np.linalg.norm(z, axis=1)) <= 10, np.max(np.linalg.norm(z, axis=1))
