"""``onlinecal track``: marker corners detected in rendered images against
their projections, joint angles interpolated at the frame times, frames
without a detection kept as not seen (docs/formats.md "onlinecal track")."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_pixels import camera_setup

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.io.corner_noise import WIDTHS, _offset_columns, corner_scales
from onlinecal.io.corners import cell_widths
from onlinecal.io.joint_stream import JointStream
from onlinecal.io.logs import PixelArrays, dumps_toml, read_log, write_pixel_log
from onlinecal.numerics.rotations import transform
from onlinecal_sim.images import image_world
from onlinecal_sim.render import render_markers


def undistorted_setup() -> dict:
    data = camera_setup()
    for cam in data["camera"]:
        cam.update(distortion="none", coefficients=[])
    return data


def object_pose(k):
    """Frame k's object pose in the left camera: marker 0 faces the camera at
    400-490 units (70-80 px across); frame 3 turns it away (nothing seen)."""
    turn = np.pi + 0.3 if k != 3 else 0.0
    return transform([10.0 * k - 20, 5.0, 400.0 + 30 * k],
                     Rotation.from_rotvec([turn, 0.4 - 0.1 * k, 0.2]).as_quat())


def write_frames(root):
    """Five frames at 10 Hz of the left camera (the right one has no images)
    and a joint stream at 25 Hz, linear in time, in ``root/frames``; returns
    the folder, the setup's path, the setup, the frame times and the joint
    rates."""
    frames = root / "frames"
    (frames / "left").mkdir(parents=True)
    setup_path = root / "setup.toml"
    setup_path.write_text(dumps_toml(undistorted_setup()))
    setup = oc.load_setup(setup_path)
    import cv2
    times = 0.1 * np.arange(5) + 0.03
    for k in range(5):
        cv2.imwrite(str(frames / "left" / f"{k:04d}.png"),
                    render_markers(setup.rig.cameras[0], setup.markers, object_pose(k)))
    (frames / "frames.csv").write_text(
        "frame,t\n" + "".join(f"{k:04d},{t!r}\n" for k, t in enumerate(times.tolist())))
    tj = np.arange(0.0, 0.6, 0.04)
    rates = np.array([0.5, -1.0, 2.0])
    q = np.array([0.1, 0.0, -0.2]) + np.outer(tj, rates)
    (frames / "joints.csv").write_text(
        "t,q1,q2,q3\n" + "".join(",".join(map(repr, row)) + "\n"
                                 for row in np.column_stack([tj, q]).tolist()))
    return frames, setup_path, setup, times, rates


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """:func:`write_frames` tracked through the CLI."""
    root = tmp_path_factory.mktemp("track")
    frames, setup_path, setup, times, rates = write_frames(root)
    rc = main(["track", str(frames), "--setup", str(setup_path), "--out", str(root / "log")])
    return rc, setup, read_log(root / "log"), times, rates


def test_an_unreadable_image_is_skipped_and_counted(tracked, tmp_path, capsys):
    """Frame 1's image truncated to half its bytes and frame 4's not an
    image at all: each is skipped with a warning naming it, the run
    finishes, the summary counts them and the log marks them
    (``images_skipped``); they read as not seen, and the other frames see
    what they saw before."""
    frames, setup_path, _, _, _ = write_frames(tmp_path)
    first = frames / "left" / "0001.png"
    first.write_bytes(first.read_bytes()[:first.stat().st_size // 2])
    (frames / "left" / "0004.png").write_bytes(b"not an image")
    capsys.readouterr()
    rc = main(["track", str(frames), "--setup", str(setup_path), "--out", str(tmp_path / "log")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    for name in ("0001", "0004"):
        assert (f"track: warning: {frames / 'left' / name}.png: unreadable or truncated image, "
                f"skipped (camera 'left' sees nothing in frame {name})") in err
    assert "; 2 unreadable images skipped (images_skipped in the log)" in out
    log = read_log(tmp_path / "log")
    assert log.images_skipped.dtype == bool
    assert np.argwhere(log.images_skipped).tolist() == [[1, 0], [4, 0]]
    before = tracked[2]
    seen = np.all(np.isfinite(log.pixels), axis=-1)
    assert not seen[[1, 4]].any()
    np.testing.assert_array_equal(seen[[0, 2, 3]],
                                  np.all(np.isfinite(before.pixels[[0, 2, 3]]), axis=-1))
    assert before.images_skipped is not None and not before.images_skipped.any()


def test_track_finds_the_corners_of_rendered_markers(tracked, capsys):
    """Every visible corner is found and lies on its projection: RMS below
    0.02 px and none beyond 0.06 px (the corners from the marker's sides on
    renders without blur or noise: measured 0.006 px and 0.021 px; the
    bound is measured, not derived)."""
    rc, setup, log, times, _ = tracked
    assert rc == 0
    cam = setup.rig.cameras[0]
    errors = []
    for k in range(5):
        T = object_pose(k)
        uv, _ = cam.project(setup.object_points @ T[:3, :3].T + T[:3, 3])
        seen = np.all(np.isfinite(log.pixels[k, 0]), axis=-1)
        if k == 3:
            assert not seen.any()          # turned away: kept, not seen
            continue
        assert seen[:4].all() and not seen[4:].any()   # marker 7 faces away from the camera
        errors.append(log.pixels[k, 0, :4] - uv[:4])
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e ** 2)) < 0.02 and np.abs(e).max() < 0.06, e
    assert np.all(np.isnan(log.pixels[:, 1]))                  # no images of "right"
    np.testing.assert_allclose(log.t, times)


def test_track_interpolates_the_joint_stream(tracked):
    """Linear joints: interpolation and finite differences are exact (to rounding)."""
    _, _, log, times, rates = tracked
    np.testing.assert_allclose(log.q, np.array([0.1, 0.0, -0.2]) + np.outer(times, rates),
                               atol=1e-12)
    np.testing.assert_allclose(log.qdot, np.broadcast_to(rates, log.qdot.shape), atol=1e-9)


def test_the_log_keeps_the_joint_stream_and_reads_it_at_an_offset(tracked, tmp_path):
    """The tracked log holds the joint stream it was read from; its frames
    read at the stamps plus 20 ms are the stream there (linear joints:
    exact), marked with ``joints_at``; a log with half the stream is refused."""
    _, _, log, times, rates = tracked
    assert log.joint_t.shape == (15,) and log.joint_q.shape == (15, 3)
    frames = list(log.samples(joints_at=0.02))
    np.testing.assert_allclose([s.q for s in frames],
                               np.array([0.1, 0.0, -0.2]) + np.outer(times + 0.02, rates),
                               atol=1e-12)
    assert all(s.joints_at == 0.02 for s in frames)
    write_pixel_log(tmp_path, log.setup, PixelArrays(log.t, log.q, log.qdot, log.pixels))
    with np.load(tmp_path / "samples.npz") as z:
        arrays = dict(z)
    np.savez(tmp_path / "samples.npz", **arrays, joint_t=log.joint_t)
    with pytest.raises(oc.LogError, match="joint_t and joint_q"):
        read_log(tmp_path)


def test_joint_stream_outside_its_span_and_bad_times():
    """A quadratic path: the stream's central differences are exact inside
    it, and so is the cubic Hermite interpolant between two inner samples
    (a cubic with exact end slopes reproduces a quadratic): q, qdot and
    qddot to rounding."""
    times = np.arange(5.0)
    s = JointStream(times, np.column_stack([times ** 2, 3 - times]))
    q, qdot, qddot, inside = s.at(np.array([-0.5, 1.25, 2.5, 4.5]))
    assert inside.tolist() == [False, True, True, False]
    t = np.array([1.25, 2.5])
    np.testing.assert_allclose(q[1:3], np.column_stack([t ** 2, 3 - t]), atol=1e-12)
    np.testing.assert_allclose(qdot[1:3], np.column_stack([2 * t, [-1, -1]]), atol=1e-12)
    np.testing.assert_allclose(qddot[1:3], [[2, 0], [2, 0]], atol=1e-12)
    assert np.isnan(q[[0, 3]]).all() and np.isnan(qddot[[0, 3]]).all()
    # a gap (an interval > 5x the median one): nothing interpolated across it
    g = JointStream(np.array([0.0, 1.0, 2.0, 3.0, 10.0, 11.0]), np.zeros((6, 1)))
    assert g.at(np.array([2.5, 5.0, 10.5]))[3].tolist() == [True, False, True]
    with pytest.raises(oc.LogError, match="times must increase strictly"):
        JointStream(np.array([0.0, 1.0, 1.0]), np.zeros((3, 1)))


def test_track_errors_name_the_file(tmp_path, capsys):
    setup_path = tmp_path / "setup.toml"
    setup_path.write_text(dumps_toml(undistorted_setup()))
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "frames.csv").write_text("frame,time\n0,0.0\n")
    rc = main(["track", str(tmp_path / "frames"), "--setup", str(setup_path),
               "--out", str(tmp_path / "log")])
    assert rc == 2
    assert "frames.csv: expected the header frame,t" in capsys.readouterr().err


def test_corner_noise_groups_shifts_and_blunders_from_the_rigid_object():
    """Projections of the 24 corners of the marker cube in a radtan camera,
    60 poses, each marker's border cell its own (its 8 cells across; those
    under 0.5 px, seen edge-on, left out as no detector finds them);
    corners of a cell under 4.4 px with noise 0.3 px, the others 0.05 px;
    every side's edge moved by an offset that grows with its own border
    cell w (-0.45 + 0.07 w px: 0.24 px in on a cell of 3 px, 0.11 px out
    on 8 px); one corner 5 px off. :func:`corner_scales` finds the two
    noises' ratio (6) within 15% (the narrow corners' noise from a few
    hundred redundant coordinates: a relative standard error of 4%, so
    the ratio's 99.9% spread is about +-13%), moves the corners within
    0.08 px RMS of where the true offsets move them on the narrow markers
    and 0.01 px on the wide (3 standard errors of a corner's move, 1.4
    times its offset's: the narrow corners spread over four groups of
    88-204, 0.3 / sqrt(2 n) = 0.015-0.023 px each; the wide ones over two
    of 208 and 560, 0.05 / sqrt(2 n) = 0.0015-0.0025 px), drops the blunder's
    marker alone, and gives scales of RMS 1."""
    world = image_world(1)
    cam, markers = world.setup.rig.cameras[0], world.setup.markers
    X = markers.points()
    rng = np.random.default_rng(4)
    poses = [transform(rng.uniform(-20, 20, 3) + [0, 0, 160],
                       Rotation.random(random_state=rng).as_quat()) for _ in range(60)]
    exact = np.array([[cam.project(X @ T[:3, :3].T + T[:3, 3])[0]] for T in poses])
    cells = np.repeat([[[cell_widths(q, markers.cells).min() for q in e.reshape(-1, 4, 2)]]
                       for e in exact[:, 0]], 4, axis=-1)
    narrow = cells < 4.4
    noise = np.where(narrow, 0.3, 0.05)[..., None] * rng.standard_normal(exact.shape)
    truth = np.concatenate([-0.45 + 0.07 * np.array(WIDTHS), np.full(6, 0.07)])
    pixels = exact + noise + np.einsum("...od,o->...d", _offset_columns(exact, cells), truth)
    pixels[7, 0, 2] += [5.0, 0.0]
    pixels[cells < 0.5] = np.nan                # seen edge-on: no detector finds them
    moved, scale = corner_scales(world.setup.rig, X, pixels, cells)
    kept = np.isfinite(moved[..., 0])
    assert not kept[7, 0, :4].any() and kept.sum() == (cells >= 0.5).sum() - 4
    ratio = np.nanmean(scale[narrow]) / np.nanmean(scale[~narrow])
    assert abs(ratio / 6 - 1) < 0.15, ratio
    # the truth's offsets through the same (noisy) corners' geometry
    ideal = pixels - np.einsum("...od,o->...d", _offset_columns(pixels, cells), truth)
    left = np.linalg.norm(moved - ideal, axis=-1)
    assert np.sqrt(np.nanmean(left[narrow] ** 2)) < 0.08 \
        and np.sqrt(np.nanmean(left[~narrow] ** 2)) < 0.01, \
        (np.sqrt(np.nanmean(left[narrow] ** 2)), np.sqrt(np.nanmean(left[~narrow] ** 2)))
    assert abs(np.sqrt(np.mean(scale[kept] ** 2)) - 1) < 1e-12
