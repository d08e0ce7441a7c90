"""Pose and position measurements (docs/formats.md "Other measuring devices"):
the factor's Jacobian, the setup and log formats, the gauge, online against
batch, consistency with known and estimated noise, outliers, a wrong noise
model, checkpoints and the command line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from clirun import run_cli
from restore import stepped_twins
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.factors.device import DeviceFactor
from onlinecal.io.logs import read_log, write_device_log
from onlinecal.model.devices import DeviceSetup
from onlinecal.model.tables import robot_table
from onlinecal_sim.devices import DeviceScenario, build_device_world, run_device

BASE = ("theta1", "alpha0", "a0", "d1")         # absorbed by the world pose
LAST = ("theta7", "d7")                         # absorbed by the flange pose


def _world(**kw):
    return build_device_world(DeviceScenario(**kw))


@pytest.mark.parametrize("kind", ["pose", "position"])
@pytest.mark.parametrize("sensor", ["flange", "world"])
def test_jacobian_matches_finite_differences(kind, sensor):
    w = _world(kind=kind, sensor=sensor, samples=4)
    f = DeviceFactor(w.setup)
    e = w.true_errors
    H = f.jacobian(e, w.q)
    z0 = f.predict(e, w.q)
    h = 1e-6
    num = np.empty_like(H)
    for k in range(e.size):
        d = np.zeros(e.size)
        d[k] = h
        num[..., k] = (f.residual(f.predict(e + d, w.q), z0)
                       - f.residual(f.predict(e - d, w.q), z0)) / (2 * h)
    # central differences: truncation ~h^2 |f'''| ~ 1e-12, rounding ~1e-16 / h ~ 1e-10
    assert np.abs(H - num).max() < 1e-8 * max(1.0, np.abs(H).max())


def test_gauge_pins_base_and_last_joint_and_a_point_targets_rotation():
    pose = run_device(_world(kind="pose", sensor="flange"), 0)
    names = _world().setup.parameters().names
    pinned = {n for k, n in enumerate(names) if k not in pose.active}
    assert pinned == set(BASE + LAST)
    point = run_device(_world(kind="position", sensor="world"), 0)
    pinned = {n for k, n in enumerate(names) if k not in point.active}
    # a reflector is a point: the rotation of its flange pose is not seen
    assert pinned == set(BASE + LAST + ("mount_rx", "mount_ry", "mount_rz"))


@pytest.mark.parametrize("kind,sensor", [("pose", "flange"), ("position", "world")])
def test_online_equals_batch_and_is_consistent(kind, sensor):
    """8 noise draws, noise estimated ("auto"): the online estimate equals the
    batch ML of the same frames to 0.1 of its 1-sigma (it relinearises
    every frame, docs/model.md section 12), and the mean NEES lies in its
    two-sided 99% chi-square band."""
    world = _world(kind=kind, sensor=sensor, estimate_noise=True)
    truth = world.gauge_errors
    runs = [run_device(world, k) for k in range(8)]
    nees = []
    for r in runs:
        sd = np.sqrt(np.diag(r.covariance))
        assert np.median(np.abs(r.online - r.batch) / sd) < 0.1
        e = r.online - truth[r.active]
        nees.append(e @ np.linalg.solve(r.covariance, e))
    k = runs[0].active.size
    lo, hi = chi2.ppf([0.005, 0.995], len(runs) * k) / len(runs)
    assert lo < np.mean(nees) < hi
    # the estimated noise: 8 x 80+ rows per group, so a few percent
    for r in runs:
        assert r.sigmas["sigma_position"] == pytest.approx(1e-4, rel=0.15)


def test_gross_outliers_are_rejected_and_do_not_move_the_estimate():
    world = _world(kind="pose", sensor="flange")
    frames = world.frames(3)
    clean = oc.Calibrator(world.setup)
    for f in frames:
        clean.step(f)
    bad = list(frames)
    for k in (5, 40, 70):                         # a mis-detected board: 5 cm off
        z = bad[k].z.copy()
        z[:3, 3] += [0.05, 0.0, 0.0]
        bad[k] = dataclasses.replace(bad[k], z=z)
    cal = oc.Calibrator(world.setup)
    for f in bad:
        cal.step(f)
    assert cal.rejected["outlier_frame"] == 3
    assert cal.used == len(frames) - 3
    sd = np.sqrt(np.diag(cal.filter.P))
    shift = (cal.filter.e - clean.filter.e)[cal.filter.active] / sd
    # three of 100 frames gone: the estimate moves by a fraction of its sigma
    assert np.abs(shift).max() < 1.0


def test_a_noise_model_that_does_not_explain_the_data_is_reported():
    """The data's noise is 3x what the setup states (unmodelled elasticity
    looks like this): the NIS per dof runs near 9 and the health watch says
    so at every frame once its window holds half its frames. The change test
    is off: to it, innovations 3x too large also look like jumps, and each
    jump it takes restarts the watch."""
    world = _world(kind="pose", sensor="flange", samples=120)
    noisy = dataclasses.replace(world, scenario=dataclasses.replace(
        world.scenario, sigma_position=3e-4, sigma_rotation=3e-3))
    watch_only = dataclasses.replace(oc.Config().filter, change_probability=0.0)
    cal = oc.Calibrator(world.setup, watch_only)
    health = [cal.step(f).health for f in noisy.frames(0)]
    assert set(health[-len(health) // 2:]) == {"inconsistent"}


def test_checkpoint_restore_is_bit_identical():
    world = _world(kind="pose", sensor="flange", estimate_noise=True)
    _, pairs = stepped_twins(world.setup, world.frames(1), 45)
    for ea, eb in pairs:
        assert np.array_equal(ea.errors, eb.errors)
        assert np.array_equal(ea.covariance, eb.covariance)


def test_first_fit_is_spread_over_steps_and_restores_mid_fit(monkeypatch):
    """The first fit runs ``DEVICE_STEP_UNITS`` of its pieces a step (the
    steps say ``deferred``), ends with the fit :func:`fit_device` makes of
    the same frames in one call, bit for bit, and a checkpoint taken while
    it runs continues bit-identically (its pieces replayed)."""
    from onlinecal.estimators.device.filter import DeviceFilter
    from onlinecal.estimators.device.fit import fit_device
    from onlinecal.estimators.work_units import DEVICE_STEP_UNITS, GAUGE_UNITS, WHITEN_UNITS
    world = _world(kind="pose", sensor="flange", estimate_noise=True)
    frames = world.frames(1)
    ended, start = [], DeviceFilter._start
    monkeypatch.setattr(DeviceFilter, "_start", lambda f: ended.append(f._job.fit) or start(f))
    cal = oc.Calibrator(world.setup)
    n, done = cal.filter.identify_after, []
    options = cal.filter._fit_options(None)           # the fit's, at its start
    for f in frames[:n + 40]:
        deferred = cal.step(f).deferred
        if cal.filter._job is not None:
            done.append(cal.filter._job.done)
        if not deferred and cal.filter.x is not None:
            break
    assert len(done) >= 2 and len(ended) == 1         # the fit took more than one step
    largest_piece = WHITEN_UNITS + GAUGE_UNITS
    assert max(np.diff([0] + done)) < DEVICE_STEP_UNITS + largest_piece
    one_go = fit_device(world.setup, frames[:n], **options)
    assert np.array_equal(ended[0].errors, one_go.errors)
    assert np.array_equal(ended[0].covariance, one_go.covariance)
    monkeypatch.undo()
    _, pairs = stepped_twins(world.setup, frames, n + 1)
    for ea, eb in pairs:
        assert np.array_equal(ea.errors, eb.errors)
        assert np.array_equal(ea.covariance, eb.covariance)


def test_bad_frames_are_rejected_with_a_reason():
    world = _world(kind="pose", sensor="flange", samples=30)
    frames = world.frames(0)
    cal = oc.Calibrator(world.setup)
    for f in frames:
        cal.step(f)
    before = cal.filter.e.copy()
    f = frames[-1]
    cases = {
        "non_finite": dataclasses.replace(f, t=1e6, z=f.z * np.nan),
        "bad_shape": dataclasses.replace(f, t=1e6 + 1, q=f.q[:3]),
    }
    not_rigid = f.z.copy()
    not_rigid[:3, :3] *= 2
    cases["non_finite "] = dataclasses.replace(f, t=1e6 + 2, z=not_rigid)
    cases["time_order"] = f
    for reason, frame in cases.items():
        assert cal.step(frame).reason == reason.strip()
    assert cal.step("not a frame").reason == "bad_shape"
    assert np.array_equal(cal.filter.e, before)


def test_setup_errors_name_the_key():
    table = robot_table(oc.robots.panda())
    with pytest.raises(oc.SetupError, match="sigma_position"):
        DeviceSetup.from_dict({"robot": table, "measurement": {"kind": "pose",
                                                               "sigma_position": "often"}})
    with pytest.raises(oc.SetupError, match="kind"):
        DeviceSetup.from_dict({"robot": table, "measurement": {"kind": "laser"}})
    with pytest.raises(oc.SetupError, match="sensor"):
        DeviceSetup.from_dict({"robot": table, "measurement": {"kind": "pose", "sensor": "x"}})


def test_log_round_trip_and_shape_errors(tmp_path):
    world = _world(kind="position", sensor="world", samples=12)
    frames = world.frames(0)
    z = np.array([f.z for f in frames])
    write_device_log(tmp_path / "log", world.setup, [f.t for f in frames], world.q, z,
                     cov=np.tile(np.eye(3) * 1e-8, (12, 1, 1)))
    log = read_log(tmp_path / "log")
    assert np.array_equal(log.z, z) and log.cov.shape == (12, 3, 3)
    assert log.setup.kind == "position" and log.setup.sensor == "world"
    np.testing.assert_allclose(log.setup.robot.mount, world.setup.robot.mount, atol=1e-15)
    write_device_log(tmp_path / "bad", world.setup, [f.t for f in frames], world.q, z[:, :2])
    with pytest.raises(oc.LogError, match="'position'"):
        read_log(tmp_path / "bad")


def test_cli_holdout_batch_and_estimated_noise(tmp_path):
    sim = run_cli("simulate", "--measurement", "pose", "--auto-noise", "--out", "log",
                  cwd=tmp_path)
    assert sim.returncode == 0, sim.stderr
    res = run_cli("calibrate", "log", "--holdout", "0.2", "--out", "r.json", cwd=tmp_path)
    assert res.returncode == 0 and "held-out 20 frames" in res.stdout, res.stderr
    resb = run_cli("calibrate", "log", "--holdout", "0.2", "--batch", "--out", "rb.json",
                   cwd=tmp_path)
    assert resb.returncode == 0, resb.stderr
    r, rb = (json.loads((tmp_path / f).read_text()) for f in ("r.json", "rb.json"))
    v = r["validation"]
    assert v["frames"] == 20
    # the nominal arm misses by millimetres; the calibrated one by its noise:
    # sqrt(3) x 0.1 mm for a 3-D distance
    assert v["rms_position_after"] < 0.3e-3 < 1e-3 < v["rms_position_before"]
    assert v["rms_rotation_after"] < v["rms_rotation_before"]
    assert rb["validation"]["rms_position_after"] == pytest.approx(v["rms_position_after"],
                                                                   rel=0.05)
    assert set(r["noise"]) == {"sigma_position", "sigma_rotation"}
    assert r["noise"]["sigma_position"] == pytest.approx(1e-4, rel=0.2)
    assert r["parameters"]["theta1"]["identifiable"] is False
    assert rb["estimator"] == "batch"
    bad = run_cli("calibrate", "log", "--holdout", "1.5", cwd=tmp_path)
    assert bad.returncode == 2 and "--holdout" in bad.stderr


def test_a_frames_own_covariance_weighs_it():
    """Frames carrying cov = diag(sigma^2) give the estimate and covariance
    of the setup's known sigmas (to rounding)."""
    world = _world(kind="pose", sensor="flange", samples=60)
    frames = world.frames(2)
    s = world.scenario
    cov = np.diag([s.sigma_rotation ** 2] * 3 + [s.sigma_position ** 2] * 3)
    known, given = oc.Calibrator(world.setup), oc.Calibrator(world.setup)
    for f in frames:
        known.step(f)
        given.step(dataclasses.replace(f, cov=cov))
    sd = np.sqrt(np.diag(known.filter.P))
    np.testing.assert_allclose(given.filter.x / sd, known.filter.x / sd, atol=1e-6)
    np.testing.assert_allclose(given.filter.P, known.filter.P, rtol=1e-6)
