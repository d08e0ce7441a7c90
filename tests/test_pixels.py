"""Setups of pixel cameras ([[camera]], [cameras]) and markers ([object]
dictionary), their logs (samples.npz ``pixels``), and the full estimator
on them: simulate raw, distorted pixels -> calibrate -> link errors
against the Cramér-Rao bound (docs/formats.md "Cameras")."""

import dataclasses
import tomllib

import numpy as np
import pytest
from restore import stepped_twins
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.io.logs import PixelArrays, dumps_toml, read_log, write_pixel_log
from onlinecal.model.config import FilterConfig, Scenario
from onlinecal.model.markers import CORNERS
from onlinecal_sim import build_world
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.stream import stream
from onlinecal_sim.study import bound, nees_band, run_online, truth_for

RADTAN = (-0.25, 0.08, 1e-3, -5e-4, 0.0)

ROBOT = {"alpha": [0.0, 1.5707963267948966, 0.0], "a": [0.0, 0.0, 400.0],
         "theta_offset": [0.0, 0.0, 0.0], "d": [0.0, 0.0, 0.0],
         "mount": {"translation": [0.0, 0.0, 100.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}}


def camera_setup(**changes) -> dict:
    """A setup.toml of two [[camera]] tables and two markers."""
    cam = {"name": "left", "width": 640, "height": 480, "fx": 600.0, "fy": 600.0,
           "cx": 320.0, "cy": 240.0, "distortion": "radtan",
           "coefficients": [-0.1, 0.01, 0.0, 0.0, 0.0], "translation": [-25.0, 0.0, 0.0],
           "quaternion": [0.0, 0.0, 0.0, 1.0]}
    data = {"robot": ROBOT, "cameras": {"pixel_sigma": 0.3},
            "camera": [cam, dict(cam, name="right", translation=[25.0, 0.0, 0.0],
                                 distortion="equidistant", coefficients=[0.01, 0, 0, 0])],
            "object": {"dictionary": "DICT_APRILTAG_36h11", "marker": [
                {"id": 0, "size": 40.0, "translation": [0.0, 0.0, 50.0],
                 "quaternion": [0.0, 0.0, 0.0, 1.0]},
                {"id": 7, "size": 30.0, "translation": [50.0, 0.0, 0.0],
                 "quaternion": [0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)]}]},
            "motion": {"model": "constant_rotation", "translation_degree": 1,
                       "sample_interval": 0.1}}
    data.update(changes)
    return data


def test_camera_setup_reads_cameras_and_marker_corners():
    s = oc.Setup.from_dict(camera_setup())
    assert isinstance(s.rig, oc.CameraRig) and [c.name for c in s.rig.cameras] == ["left",
                                                                                  "right"]
    assert s.rig.image_sigma == 0.3 and s.rig.cameras[1].distortion == "equidistant"
    np.testing.assert_allclose(s.rig.cameras[0].pose[:3, 3], [-25.0, 0.0, 0.0])
    # SENSORS.md: 4 points per marker, index 4 * place + corner, OpenCV's order
    pts = s.object_points
    assert pts.shape == (8, 3)
    np.testing.assert_allclose(pts[:4], [[-20, 20, 50], [20, 20, 50], [20, -20, 50],
                                         [-20, -20, 50]])
    # the second marker's frame is turned 90 deg about y: its z (out of the face) is +x
    np.testing.assert_allclose(pts[4:], CORNERS * 30 @ np.array([[0, 0, -1], [0, 1, 0],
                                                                 [1, 0, 0]]) + [50, 0, 0],
                               atol=1e-12)
    back = oc.Setup.from_dict(tomllib.loads(dumps_toml(s.to_dict())))
    assert back.markers.ids == (0, 7)
    np.testing.assert_allclose(back.object_points, pts, atol=1e-12)
    assert [c.coefficients.tolist() for c in back.rig.cameras] == \
        [c.coefficients.tolist() for c in s.rig.cameras]


@pytest.mark.parametrize("changes, message", [
    ({"cameras": {"pixel_sigma": "half"}}, r"\[cameras\] pixel_sigma: expected a number"),
    ({"cameras": {"pixel_sigma": -1.0}}, r"\[cameras\] pixel_sigma: must be positive"),
    ({"cameras": {}}, r"\[cameras\] pixel_sigma: is required"),
    ({"cameras": {"pixel_sigma": 0.3, "file": "nope.yaml"}, "camera": None},
     r"nope.yaml: file not found"),
    ({"cameras": {"pixel_sigma": 0.3, "file": "nope.yaml"}},
     r"camera: give either \[cameras\] file or \[\[camera\]\] tables"),
    ({"camera": []}, r"camera: a \[cameras\] setup needs at least one"),
    ({"stereo": {}}, r"stereo: give either \[stereo\] or \[\[camera\]\]"),
])
def test_bad_camera_setup_names_the_key(changes, message):
    data = {k: v for k, v in camera_setup(**changes).items() if v is not None}
    with pytest.raises(oc.SetupError, match=message):
        oc.Setup.from_dict(data, "setup.toml")


def test_bad_camera_table_names_the_table_and_key():
    data = camera_setup()
    data["camera"][1] = dict(data["camera"][1], distortion="fisheye")
    with pytest.raises(oc.SetupError, match=r"\[\[camera\]\] #2.*distortion: 'fisheye'"):
        oc.Setup.from_dict(data, "setup.toml")
    data = camera_setup()
    data["camera"][0] = dict(data["camera"][0], fx="600")
    with pytest.raises(oc.SetupError, match=r"setup.toml \[\[camera\]\] #1 fx: expected a number"):
        oc.Setup.from_dict(data, "setup.toml")


@pytest.mark.parametrize("marker, message", [
    ({"dictionary": "DICT_NOPE"}, "object.dictionary: 'DICT_NOPE'"),
    ({"marker": [{"id": 587, "size": 1.0, "translation": [0, 0, 0],
                  "quaternion": [0, 0, 0, 1]}]}, "object.marker id: 587 is not in"),
    ({"marker": []}, "at least one"),
    ({"points": [[0, 0, 0]]}, "give either points or dictionary"),
])
def test_bad_markers_name_the_key(marker, message):
    data = camera_setup()
    data["object"] = dict(data["object"], **marker)
    with pytest.raises(oc.SetupError, match=message):
        oc.Setup.from_dict(data, "setup.toml")


def test_two_stage_refuses_cameras_clearly():
    s = oc.Setup.from_dict(camera_setup())
    with pytest.raises(oc.ConfigError, match=r"\[filter\] estimator: .*estimator = \"full\""):
        oc.Calibrator(s, FilterConfig(estimator="two_stage"))


def test_pixel_log_round_trip_and_shape_errors(tmp_path):
    s = oc.Setup.from_dict(camera_setup())
    N, P = 3, s.object_points.shape[0]
    pixels = np.full((N, 2, P, 2), np.nan)
    pixels[:, 0, :3] = 100.0
    q, qdot = np.zeros((N, 3)), np.ones((N, 3))
    write_pixel_log(tmp_path / "log", s, PixelArrays(np.arange(N) * 0.1, q, qdot, pixels))
    log = read_log(tmp_path / "log")
    assert np.array_equal(log.pixels, pixels, equal_nan=True) and np.array_equal(log.qdot, qdot)
    frames = list(log.samples())
    assert frames[0].pixels.shape == (2, P, 2) and frames[0].observed().sum() == 3
    write_pixel_log(tmp_path / "bad", s, PixelArrays(np.arange(N) * 0.1, q, qdot, pixels[:, :1]))
    with pytest.raises(oc.LogError, match=r"array 'pixels' has shape \[3, 1, 8, 2\], "
                                          r"expected \[3, 2, 8, 2\]"):
        read_log(tmp_path / "bad")


def pixel_world(cameras):
    return build_world(dataclasses.replace(Scenario(), pixel_cameras=cameras,
                                           distortion="radtan",
                                           distortion_coefficients=RADTAN))


@pytest.mark.parametrize("cameras", [2, 1], ids=["stereo", "mono"])
def test_full_estimator_on_distorted_pixels_reaches_the_bound(cameras):
    """Two or one radtan cameras (the mono pose fixed by the known object):
    80 frames streamed through the full estimator. Its 1-sigma equals the
    Cramér-Rao bound of the same frames (to 5%), every identifiable error
    is within 4 bounds of the truth (a N(0, 1) beyond 4: 6e-5 per
    parameter), and the NEES over them is below chi2(8)'s 99.9% quantile."""
    world = pixel_world(cameras)
    run = run_online(world, oc.Config(scenario=world.scenario), 80, (80,), keep_frames=True)
    names = run.names
    truth = truth_for(world, [n for n in run.calibrator.params.names if n not in names])
    b = np.array([bound(world, run.frames, truth)[n] for n in names])
    err = run.estimates[80] - truth.vector(names)
    assert run.calibrator.used == 80
    np.testing.assert_allclose(run.std[80] / b, 1.0, atol=0.05)
    assert np.all(np.abs(err) < 4 * b), err / b
    assert err @ np.linalg.solve(run.cov[80], err) < chi2.ppf(0.999, len(names))


def test_simulated_pixel_log_calibrates_from_the_command_line(tmp_path, capsys):
    from onlinecal.cli import main
    write_simulated_log(pixel_world(1).scenario, tmp_path / "log", samples=30)
    log = read_log(tmp_path / "log")
    assert log.pixels.shape == (30, 1, 4, 2) and log.qdot.shape == (30, 3)
    assert main(["calibrate", str(tmp_path / "log"), "--out", str(tmp_path / "r.json")]) == 0
    assert "30 frames used, 0 rejected" in capsys.readouterr().out


def test_pixel_checkpoint_restores_bit_identically():
    """A mono pixel run checkpointed inside its early window (the window's
    pixels in the record) and restored continues exactly as the original."""
    world = pixel_world(1)
    a, pairs = stepped_twins(world.setup, list(stream(world, samples=40)), 15)
    for ea, eb in pairs:
        assert ea.link_errors == eb.link_errors and ea.link_std == eb.link_std
    assert a.used == 40


def auto_noise(setup, sigma=None):
    """``setup`` with ``[cameras] pixel_sigma`` = ``sigma`` (None: "auto")."""
    return dataclasses.replace(setup, rig=dataclasses.replace(setup.rig, image_sigma=sigma))


def noise_interval(dof: int, probability: float = 0.999) -> tuple[float, float]:
    """Two-sided interval of sigma_hat / sigma for a variance estimate of
    ``dof`` degrees of freedom (``dof sigma_hat^2 / sigma^2 ~ chi2(dof)``)."""
    return tuple(np.sqrt(chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], dof) / dof))


def link_outcome(world, cal, e):
    names = tuple(n for n in cal.params.names if e.identifiable[n])
    truth = truth_for(world, [n for n in cal.params.names if n not in names])
    err = np.array([e.link_errors[n] for n in names]) - truth.vector(names)
    return err, cal.link_covariance(names)


def test_auto_pixel_sigma_setup_round_trips_and_refuses_a_scale():
    s = oc.Setup.from_dict(camera_setup(cameras={"pixel_sigma": "auto"}))
    assert s.rig.image_sigma is None
    assert s.to_dict()["cameras"]["pixel_sigma"] == "auto"
    assert oc.Setup.from_dict(tomllib.loads(dumps_toml(s.to_dict()))).rig.image_sigma is None
    with pytest.raises(oc.ConfigError, match=r"\[filter\] measurement_scale: .*\"auto\""):
        oc.Calibrator(s, FilterConfig(measurement_scale=2.0))


def test_auto_pixel_sigma_estimates_the_noise_and_keeps_the_filter_consistent():
    """Two radtan cameras, 0.5 px noise, ``pixel_sigma = "auto"``, 8 seeded
    runs of 80 frames. Each run's estimate is within the 99.9% interval of
    a variance estimate over its redundancy (the coordinates less the
    state's parameters, ``dof sigma_hat^2 / sigma^2 ~ chi2(dof)``: about
    +-9% here), and the mean NEES of the link errors over the runs is
    within the 95% band of chi2(8 runs x 8 dof) / 8."""
    world = pixel_world(2)
    setup = auto_noise(world.setup)
    runs, nees = 8, []
    for seed in range(runs):
        cal = oc.Calibrator(setup)
        frames = list(stream(world, samples=80, noise_seed=seed))
        for f in frames:
            e = cal.step(f)
        assert cal.used == 80 and cal.noise.estimated
        dof = sum(2 * int(f.observed().sum()) for f in frames) - cal.state_dim
        lo, hi = noise_interval(dof)
        assert lo < cal.noise.sigma / world.setup.rig.image_sigma < hi, (seed, cal.noise.sigma)
        err, cov = link_outcome(world, cal, e)
        nees.append(err @ np.linalg.solve(cov, err))
    lo, hi = nees_band(runs, err.size)
    assert lo < np.mean(nees) < hi, nees


def test_a_wrong_stated_pixel_sigma_against_auto():
    """The same 80 frames (0.5 px) with the noise stated at twice the truth,
    at half of it, and "auto". Twice: every frame used, but the NIS per
    dof far below chi2's 0.1% quantile and the 1-sigmas twice auto's
    (sigma scales them; to 3%, the priors' share of the information).
    Half: frames rejected as outliers and the health watch says
    inconsistent. Auto: every frame used, NIS within chi2's two-sided
    99.9% band, health ok."""
    world = pixel_world(2)
    frames = list(stream(world, samples=80, noise_seed=0))
    out = {}
    for label, sigma in (("auto", None), ("twice", 1.0), ("half", 0.25)):
        cal = oc.Calibrator(auto_noise(world.setup, sigma))
        for f in frames:
            e = cal.step(f)
        out[label] = cal, e
    cal, e = out["auto"]
    band = chi2.ppf([0.0005, 0.9995], cal.nis_dof_sum)
    assert cal.used == 80 and e.health == "ok" and band[0] < cal.nis_sum < band[1]
    twice, et = out["twice"]
    assert twice.used == 80 and twice.nis_sum < chi2.ppf(0.001, twice.nis_dof_sum)
    _, cov_auto = link_outcome(world, cal, e)
    _, cov_twice = link_outcome(world, twice, et)
    np.testing.assert_allclose(np.sqrt(np.diag(cov_twice) / np.diag(cov_auto)),
                               1.0 / cal.noise.sigma, rtol=0.03)
    half, eh = out["half"]
    assert half.rejected["outlier_frame"] > 0 and eh.health == "inconsistent"


def test_auto_pixel_sigma_in_result_json(tmp_path):
    """``onlinecal calibrate`` on a log with ``pixel_sigma = "auto"``
    reports the estimate as result.json ``noise`` (SENSORS.md), within the
    99.9% interval of its redundancy (40 mono frames of 8 coordinates less
    23 states), and its CRLB is the bound at that noise: the stated 0.5 px
    log's scaled by sigma / 0.5 (to 1%: each bound is evaluated at its own
    estimate)."""
    import json

    from onlinecal.cli import main
    world = pixel_world(1)
    write_simulated_log(world.scenario, tmp_path / "log", samples=40)
    assert main(["calibrate", str(tmp_path / "log"), "--out", str(tmp_path / "stated.json")]) == 0
    stated = json.loads((tmp_path / "stated.json").read_text())
    toml = tmp_path / "log" / "setup.toml"
    text = toml.read_text()
    assert "pixel_sigma = 0.5\n" in text and "noise" not in stated
    toml.write_text(text.replace("pixel_sigma = 0.5\n", 'pixel_sigma = "auto"\n'))
    assert main(["calibrate", str(tmp_path / "log"), "--out", str(tmp_path / "auto.json")]) == 0
    result = json.loads((tmp_path / "auto.json").read_text())
    sigma = result["noise"]["pixel_sigma"]
    lo, hi = noise_interval(40 * 8 - 23)
    assert lo < sigma / 0.5 < hi and result["samples"]["used"] == 40
    names = [n for n, v in stated["parameters"].items() if v["crlb"] is not None]
    np.testing.assert_allclose([result["parameters"][n]["crlb"] for n in names],
                               [sigma / 0.5 * stated["parameters"][n]["crlb"] for n in names],
                               rtol=0.01)


def test_auto_pixel_checkpoint_restores_bit_identically():
    """An "auto" mono run checkpointed inside its early window and one
    checkpointed after it continue exactly as the original, noise estimate
    included."""
    world = pixel_world(1)
    frames = list(stream(world, samples=50))
    for split in (15, 35):
        a, pairs = stepped_twins(auto_noise(world.setup), frames, split)
        for ea, eb in pairs:
            assert ea.link_errors == eb.link_errors and ea.link_std == eb.link_std
        assert a.noise.estimated and a.noise.sigma != 1.0


def test_per_corner_noise_scales_weigh_the_corners_and_auto_finds_their_rms():
    """Two radtan cameras, 80 frames, 4 seeded runs; points 0 and 1 have
    noise 0.5 x 0.34 px, points 2 and 3 four times that, and the frames
    say so (``Sample.pixel_scale``, scales of RMS 1: the noise's RMS is
    0.5 px). ``pixel_sigma = "auto"`` estimates the RMS within the 99.9%
    interval of a variance over its redundancy, every frame is used, and
    the mean NEES of the link errors is within the 95% band of chi2(4 runs
    x 8 dof) / 4. The scales weigh each corner by its own noise: the
    filter's 1-sigma, at the noise it estimated, is the Cramér-Rao bound
    of the frames with their scales (to 5%, as with one noise stated),
    which is 0.47 of the bound without them (the 1-sigma of a filter
    that ignored the scales)."""
    world = pixel_world(2)
    setup = auto_noise(world.setup)
    scale = np.array([1.0, 1.0, 4.0, 4.0])
    scale = np.broadcast_to(scale / np.sqrt(np.mean(scale ** 2)), (2, 4))
    runs, nees = 4, []
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        frames = [dataclasses.replace(f, pixels=f.pixels + 0.5 * scale[..., None]
                                      * rng.standard_normal(f.pixels.shape), pixel_scale=scale)
                  for f in stream(world, samples=80, noise=False)]
        cal = oc.Calibrator(setup)
        for f in frames:
            e = cal.step(f)
        assert cal.used == 80 and cal.noise.estimated
        dof = sum(2 * int(f.observed().sum()) for f in frames) - cal.state_dim
        lo, hi = noise_interval(dof)
        assert lo < cal.noise.sigma / 0.5 < hi, (seed, cal.noise.sigma)
        err, cov = link_outcome(world, cal, e)
        nees.append(err @ np.linalg.solve(cov, err))
        if seed == 0:
            names = tuple(n for n in cal.params.names if e.identifiable[n])
            truth = truth_for(world, [n for n in cal.params.names if n not in names])
            b = bound(world, frames, truth)
            flat = bound(world, [dataclasses.replace(f, pixel_scale=None) for f in frames], truth)
            std = np.sqrt(np.diag(cov)) * 0.5 / cal.noise.sigma
            np.testing.assert_allclose(std / [b[n] for n in names], 1.0, atol=0.05)
            assert np.all(np.array([b[n] / flat[n] for n in names]) < 0.75)
    lo, hi = nees_band(runs, err.size)
    assert lo < np.mean(nees) < hi, nees


def test_pixel_scale_round_trips_in_a_log_and_bad_scales_name_the_array(tmp_path):
    """``pixel_scale`` (N, C, P) is optional in a log of pixel cameras: it
    reads back into each frame's ``Sample.pixel_scale``; one that is not
    positive where a corner was seen is a LogError naming the array; a
    frame with a scale of the wrong shape or a negative one is rejected
    by the calibrator (``bad_shape``, ``non_finite``), its state unchanged."""
    s = oc.Setup.from_dict(camera_setup())
    N, P = 3, s.object_points.shape[0]
    pixels = np.full((N, 2, P, 2), np.nan)
    pixels[:, 0, :3] = 100.0
    scale = np.full((N, 2, P), np.nan)
    scale[:, 0, :3] = [0.5, 1.0, 2.0]
    q, qdot = np.zeros((N, 3)), np.ones((N, 3))
    write_pixel_log(tmp_path / "log", s,
                    PixelArrays(np.arange(N) * 0.1, q, qdot, pixels, pixel_scale=scale))
    frames = list(read_log(tmp_path / "log").samples())
    assert np.array_equal(frames[1].pixel_scale, scale[1], equal_nan=True)
    assert np.array_equal(frames[1].row_scale(frames[1].observed()), [0.5, 0.5, 1, 1, 2, 2])
    bad = scale.copy()
    bad[1, 0, 2] = 0.0
    write_pixel_log(tmp_path / "bad", s,
                    PixelArrays(np.arange(N) * 0.1, q, qdot, pixels, pixel_scale=bad))
    with pytest.raises(oc.LogError, match=r"array 'pixel_scale' must be positive"):
        read_log(tmp_path / "bad")
    cal = oc.Calibrator(s)
    f = frames[0]
    cal.step(dataclasses.replace(f, pixel_scale=f.pixel_scale[:1]))
    cal.step(dataclasses.replace(f, pixel_scale=-f.pixel_scale))
    assert dict(cal.rejected) == {"bad_shape": 1, "non_finite": 1} and cal.used == 0
