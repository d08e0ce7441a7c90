"""The camera-to-joint time offset as a state of the full estimator
(``[filter] estimate_time_offset``): its model, its accuracy against the
Cramér-Rao bound, its identifiability, and what ignoring it costs."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.model.config import Config
from onlinecal.model.measurement import predict_images
from onlinecal.model.parameters import TIME_OFFSET, ParameterSet
from onlinecal_sim.recording import record
from onlinecal_sim.study import true_motion_point

OFFSET = 0.03
#: the recordings' corner noise, as their setups state it (px per coordinate)
NOISE = 0.5


def _config(estimate: bool):
    return dataclasses.replace(Config().filter, estimate_time_offset=estimate)


@pytest.fixture(scope="module")
def recording():
    """200 frames at 10 Hz of an arm moving continuously (joints at 50 Hz),
    the images stamped 30 ms before the joints' clock says they were taken."""
    rec = record(Config().scenario, 200, time_offset=OFFSET)
    return rec, rec.samples(NOISE)


def _run(setup, frames, estimate: bool):
    cal = oc.Calibrator(setup, _config(estimate))
    used, est = [], None
    for s in frames:
        est = cal.step(s)
        if est.accepted:
            used.append(s)
    return cal, est, used


def test_the_offset_column_matches_finite_differences(recording):
    """d uv / d time_offset through q(t + offset) = q + qdot offset + qddot
    offset^2 / 2 (its derivative qdot + qddot offset times the theta columns)
    against central differences of the projected pixels."""
    rec, frames = recording
    setup = rec.world.setup
    params = ParameterSet(setup.robot, time_offset=True)
    point = true_motion_point(rec.world)
    s = frames[60]
    e = params.vector({"theta2": 0.01, "a2": 3.0, TIME_OFFSET: 0.02})

    def pixels(offset):
        f = e.copy()
        f[-1] = offset
        q, rate = params.joints(s.q, f, s.qdot, s.qddot)
        arm = params.model(f)
        return predict_images(arm, setup.rig, setup.object_points, point.R, point.x[3:6], q,
                              params.jacobian(arm, q, f, rate)), q

    (pred, q) = pixels(e[-1])
    h = 1e-6
    numeric = (pixels(e[-1] + h)[0].uv - pixels(e[-1] - h)[0].uv) / (2 * h)
    analytic = pred.H_link[..., -1]
    assert np.abs(numeric).max() > 1.0           # pixels per second: not trivially small
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    np.testing.assert_allclose(q, s.q + s.qdot * 0.02 + 0.5 * s.qddot * 0.02 ** 2)


def test_the_offset_is_estimated_at_its_bound(recording):
    """The offset within 3 of its 1-sigma of the truth (fixed seed; a normal
    variate beyond 3 sigma has probability 0.0027), that 1-sigma within 5%
    of the Cramér-Rao bound at the truth and far below the 5 ms the
    product promises, every frame used, and the link errors at their
    bound: sum((error / CRLB)^2) below the 0.999 chi-square quantile of as
    many degrees of freedom as identified errors."""
    rec, frames = recording
    cal, est, used = _run(rec.world.setup, frames, True)
    assert cal.used == len(frames) and est.health == "ok"
    truth = rec.world.truth()["link_errors"]
    bound = rec.bound(used, cal.noise, _config(True).time_offset_std)
    off = est.time_offset
    assert off["identifiable"] and abs(off["value"] - OFFSET) < 3 * off["std"], off
    assert abs(off["std"] / bound[TIME_OFFSET] - 1) < 0.05 and off["std"] < 0.005
    z = np.array([(est.link_errors[n] - truth[n]) / bound[n]
                  for n in est.link_errors if est.identifiable[n]])
    assert z.size >= 6 and np.sum(z ** 2) < chi2.ppf(0.999, z.size), z


def test_an_unmodelled_offset_biases_the_links_and_the_watch_sees_it(recording):
    """The same frames without the offset state: the link errors are off by
    more than the 0.999 chi-square quantile allows, and the health watch
    ends ``inconsistent``."""
    rec, frames = recording
    cal, est, used = _run(rec.world.setup, frames, False)
    truth = rec.world.truth()["link_errors"]
    bound = rec.bound(used, cal.noise)
    z = np.array([(est.link_errors[n] - truth[n]) / bound[n]
                  for n in est.link_errors if est.identifiable[n] and bound[n]])
    assert np.sum(z ** 2) > chi2.ppf(0.999, z.size), z
    assert est.health == "inconsistent" and est.time_offset is None


def test_a_barely_moving_arm_leaves_the_offset_undetermined(recording):
    """Joint velocities a ten-thousandth of the recording's: the data
    would determine the offset no better than its prior, so it is pinned
    and reported as not determined, not as a number."""
    rec, frames = recording
    # stamped at the true times, with the true joint angles (no offset)
    slow = [dataclasses.replace(s, t=float(tau), q=rec.path(tau), qdot=1e-4 * rec.path(tau, 1),
                                qddot=1e-4 * rec.path(tau, 2))
            for s, tau in zip(frames[:40], rec.tau)]
    cal, est, _ = _run(rec.world.setup, slow, True)
    assert est.stage == "full"
    assert est.time_offset == {"value": None, "std": None, "identifiable": False}
    assert TIME_OFFSET in cal.filter.identifiability.pinned


def test_restore_continues_bit_identically_with_the_offset(recording):
    """Checkpointed inside the early window (the window's joint rates in the
    record) and after it, a restored calibrator continues exactly."""
    rec, frames = recording
    for split in (15, 70):
        a = oc.Calibrator(rec.world.setup, _config(True))
        for s in frames[:split]:
            a.step(s)
        b = oc.Calibrator.restore(a.checkpoint())
        for s in frames[split:split + 30]:
            ea, eb = a.step(s), b.step(s)
            assert ea.time_offset == eb.time_offset and ea.link_errors == eb.link_errors


def test_frames_without_joint_rates_are_rejected(recording):
    rec, frames = recording
    cal = oc.Calibrator(rec.world.setup, _config(True))
    s = frames[0]
    assert cal.step(dataclasses.replace(s, qdot=None)).reason == "bad_shape"
    assert cal.step(dataclasses.replace(s, qddot=np.zeros(2))).reason == "bad_shape"
    assert cal.step(dataclasses.replace(s, qdot=np.full_like(s.qdot, math.nan))).reason \
        == "non_finite"
    assert cal.step(dataclasses.replace(s, qddot=None)).accepted     # qddot is optional


def test_the_offset_state_is_refused_where_it_cannot_be_estimated(recording):
    from onlinecal_sim import build_world
    stereo = build_world(Config().scenario).setup
    with pytest.raises(oc.ConfigError, match=r"estimate_time_offset.*\[\[camera\]\]"):
        oc.Calibrator(stereo, _config(True))
    two_stage = dataclasses.replace(_config(True), estimator="two_stage")
    with pytest.raises(oc.ConfigError, match="estimate_time_offset"):
        oc.Calibrator(recording[0].world.setup, two_stage)


def test_the_recording_plots_the_offset_with_its_band(recording, tmp_path):
    """``time_offset/estimate`` (ms) at every frame with a value, and
    ``time_offset/band`` its ``±2σ`` around it."""
    from rrd import read_rrd

    from onlinecal.viz.recorder import Recorder, open_recording
    rec, frames = recording
    path = tmp_path / "run.rrd"
    stream = open_recording(path, with_truth=False)
    cal = oc.Calibrator(rec.world.setup, _config(True))
    recorder = Recorder(rec.world.setup, stream)
    valued = 0
    for k, s in enumerate(frames[:40]):
        est = cal.step(s)
        recorder.step(k, s, est, cal)
        valued += est.time_offset["value"] is not None
    recorder.finish()
    stream.disconnect()
    rrd = read_rrd(path)
    value, band = rrd["/time_offset/estimate"], rrd["/time_offset/band"]
    assert valued > 0 and value["rows"] == band["rows"] == valued
    off = est.time_offset
    assert value["values"][-1] == pytest.approx([1e3 * off["value"]])
    assert band["values"][-1] == pytest.approx([1e3 * (off["value"] + 2 * off["std"]),
                                                1e3 * (off["value"] - 2 * off["std"])])


def test_a_stream_no_fit_explains_still_starts_and_is_flagged():
    """Seed 3's recording without the offset state: a fit of its early
    window drives the normal equations out of positive definiteness. The
    fit is dropped (not raised at every later step, which rejected every
    frame as non_finite with the filter never started); the filter starts
    and the health watch ends inconsistent."""
    rec = record(dataclasses.replace(Config().scenario, seed=3), 200, time_offset=OFFSET)
    cal, est, _ = _run(rec.world.setup, rec.samples(NOISE, 3), False)
    assert est.stage == "full" and "non_finite" not in cal.rejected
    assert est.health == "inconsistent"
