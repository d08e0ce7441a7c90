"""The process noise fitted online (``[filter.process_noise] link_angle /
link_length / mount = "auto"``, onlinecal.estimators.full.process_noise):
the config's keys, the block's maximum-likelihood rate, a steady arm's rate
held at 0 (its estimate the zero-noise filter's, bit for bit), a warming-up
arm's rate risen and its NEES back in the chi-square range, a rejected frame
kept out, checkpoint/restore bit-identical with the fit under way, and the
fitted rates in result.json."""

import dataclasses
import json

import numpy as np
import pytest
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.estimators.full.process_noise import (
    FALL_GAIN,
    GAIN,
    GROUPS,
    Block,
    ProcessNoiseFit,
    block_rate,
)
from onlinecal.io.logs import read_log
from onlinecal.model.config import config_from_dict, load_config
from onlinecal_sim import build_world, stream
from onlinecal_sim.cli import write_simulated_log

AUTO = {"link_angle": "auto", "link_length": "auto"}
#: a fast warm-up of the paper arm: the joint offsets by 0.05 degree and the
#: two link lengths by 0.2 (of 300), time constant 150 s, one frame a second
WARMUP = {"drift": {"warmup": {"theta2": 8.7e-4, "theta3": -8.7e-4, "a1": 0.2, "a2": 0.2},
                    "warmup_time": 150.0}}


def config(scenario: dict, process_noise: dict, **filter_keys) -> oc.Config:
    return config_from_dict({"scenario": scenario,
                             "filter": {"process_noise": process_noise, **filter_keys}})


def frames_of(cfg: oc.Config, samples: int):
    world = build_world(dataclasses.replace(cfg.scenario, samples=samples))
    return world, list(stream(world, noise_seed=0))


def run(cfg: oc.Config, samples: int):
    world, frames = frames_of(cfg, samples)
    cal = oc.Calibrator(world.setup, cfg)
    return world, frames, cal, [cal.step(f) for f in frames]


@pytest.mark.parametrize("text, message", [
    ('link_angle = "fast"', 'cfg.toml [filter.process_noise] link_angle: expected "auto" or a '
                            'number >= 0 (variance per second), got \'fast\''),
    ("link_length = -1.0", "cfg.toml [filter.process_noise] link_length: must not be negative"),
    ("mount = 1e-9", 'cfg.toml [filter.process_noise] mount: expected "auto" or leave it out '
                     "(the mount follows link_angle and link_length)"),
])
def test_bad_values_name_the_file_the_key_and_the_fix(tmp_path, text, message):
    path = tmp_path / "cfg.toml"
    path.write_text(f"[filter.process_noise]\n{text}\n")
    with pytest.raises(oc.ConfigError) as err:
        load_config(path)
    assert message in str(err.value)


def test_auto_is_for_the_full_estimator():
    with pytest.raises(oc.ConfigError) as err:
        config_from_dict({"filter": {"estimator": "two_stage",
                                     "process_noise": {"link_angle": "auto"}}})
    assert ('[filter.process_noise] link_angle: "auto" is fitted by the full estimator; set '
            '[filter] estimator = "full" or give link_angle a number') in str(err.value)
    f = config_from_dict({"filter": {"process_noise": {**AUTO, "mount": "auto"}}}).filter
    assert (f.q_link_angle, f.q_link_length, f.q_mount) == ("auto", "auto", "auto")


def test_block_rate_is_the_likelihood_maximum():
    """``D ~ N(0, V + delta W)``: moves of exactly their covariance give the
    root of the score; none give the largest fall; huge ones the ceiling."""
    rng = np.random.default_rng(1)
    B = rng.normal(size=(5, 5))
    V, M = B @ B.T + np.eye(5), rng.normal(size=(5, 2))
    W = M @ M.T
    delta, evidence = block_rate(np.zeros(5), V, W, used=0.3, ceiling=10.0)
    assert delta == -0.3 and evidence[0] == 0 and evidence[1] > 0
    delta, _ = block_rate(1e3 * np.ones(5), V, W, used=0.3, ceiling=10.0)
    assert delta == pytest.approx(9.7)
    D = np.linalg.cholesky(V + 0.5 * W) @ rng.normal(size=5)
    delta, _ = block_rate(D, V, W, used=0.0, ceiling=10.0)
    C = V + delta * W
    score = D @ np.linalg.solve(C, W @ np.linalg.solve(C, D)) - np.trace(np.linalg.solve(C, W))
    assert 0 < delta < 10 and abs(score) < 1e-9 * np.trace(np.linalg.solve(V, W))


def test_a_steady_arm_keeps_a_zero_rate_and_the_zero_noise_estimate():
    """The rise test holds the rates at 0 (1% per block's test); the auto
    filter is then the zero-noise filter, bit for bit."""
    _, _, cal, auto = run(config({}, AUTO), 250)
    _, _, _, zero = run(config({}, {}), 250)
    fit = cal.filter._process_noise
    assert not fit.rates.any() and fit.blocks[0].updates + fit.blocks[1].updates > 0
    assert np.array_equal(auto[-1].errors, zero[-1].errors)
    assert np.array_equal(auto[-1].covariance, zero[-1].covariance)


def nees(world, cal, est) -> tuple[float, int]:
    """The link errors' NEES against the truth now (base four pinned: exact)."""
    names = [n for n in cal.params.names if est.identifiable[n]]
    truth = dict(zip(world.truth_names, world.truth_errors(cal.motion_point().t)[0]))
    e = np.array([est.link_errors[n] - truth[n] for n in names])
    return float(e @ np.linalg.solve(cal.link_covariance(names), e)), len(names)


def test_a_warming_arm_raises_the_rate_until_its_nees_is_consistent():
    """Zero process noise and no change test (a drift is a run of small
    jumps, which the test would model one by one): the NEES against the
    moving truth far beyond the chi-square 99.9% quantile; "auto", with the
    change test as configured by default: the angle and length rates risen
    and the NEES below it."""
    world, _, cal, auto = run(config(WARMUP, AUTO), 300)
    _, _, zcal, zero = run(config(WARMUP, {}, change_probability=0.0), 300)
    fitted, dof = nees(world, cal, auto[-1])
    fixed, _ = nees(world, zcal, zero[-1])
    bound = chi2.ppf(0.999, dof)
    rates = dict(zip(GROUPS, cal.filter._process_noise.rates))
    assert rates["link_angle"] > 0 and rates["link_length"] > 0
    assert cal.process_noise == {g: rates[g] for g in ("link_angle", "link_length")}
    assert fixed > 10 * bound and fitted < bound


def test_a_rejected_frame_does_not_feed_the_fit():
    _, frames, cal, _ = run(config(WARMUP, AUTO), 120)
    before = cal.filter._process_noise
    bad = dataclasses.replace(frames[-1], t=frames[-1].t + 1.0,
                              uv_left=frames[-1].uv_left + 0.05)
    assert not cal.step(bad).accepted
    assert cal.filter._process_noise is before


@pytest.mark.parametrize("split", [150, 260])
def test_checkpoint_restore_is_bit_identical_with_the_fit(split):
    cfg = config(WARMUP, AUTO)
    world, frames = frames_of(cfg, 300)
    a = oc.Calibrator(world.setup, cfg)
    for f in frames[:split]:
        a.step(f)
    b = oc.Calibrator.restore(a.checkpoint())
    for f in frames[split:]:
        x, y = a.step(f), b.step(f)
        assert np.array_equal(x.errors, y.errors) and np.array_equal(x.covariance, y.covariance)
    fa, fb = a.filter._process_noise, b.filter._process_noise
    assert fa.rates.any() and np.array_equal(fa.rates, fb.rates)
    for ba, bb in zip(fa.blocks, fb.blocks):
        assert (ba is None) == (bb is None)
        if ba is not None:
            assert np.array_equal(ba.D, bb.D) and np.array_equal(ba.V, bb.V)


def test_pixel_cameras_fit_the_rate_and_restore_bit_identically():
    """One pixel camera (the same update path through the pixel factor):
    the warming arm's angle rate risen and checkpoint/restore bit-identical
    after it."""
    cfg = config({**WARMUP, "pixels": {"cameras": 1}}, AUTO)
    world, frames = frames_of(cfg, 260)
    a = oc.Calibrator(world.setup, cfg)
    for f in frames[:230]:
        a.step(f)
    b = oc.Calibrator.restore(a.checkpoint())
    for f in frames[230:]:
        x, y = a.step(f), b.step(f)
        assert np.array_equal(x.errors, y.errors) and np.array_equal(x.covariance, y.covariance)
    assert a.filter._process_noise.rates[0] > 0
    assert np.array_equal(a.filter._process_noise.rates, b.filter._process_noise.rates)


def test_result_json_reports_the_fitted_rates(tmp_path):
    """``onlinecal calibrate`` of a warming arm's log with "auto" rates:
    result.json's ``process_noise`` holds the two fitted groups' rates, both
    risen (as in the in-process run above); a fixed-rate calibrator has
    none."""
    cfg = config(WARMUP, AUTO)
    log, toml = tmp_path / "log", tmp_path / "auto.toml"
    write_simulated_log(cfg.scenario, log, samples=300)
    toml.write_text('[filter.process_noise]\nlink_angle = "auto"\nlink_length = "auto"\n')
    assert main(["calibrate", str(log), "--config", str(toml), "--out",
                 str(tmp_path / "r.json")]) == 0
    reported = json.loads((tmp_path / "r.json").read_text())["process_noise"]
    assert set(reported) == {"link_angle", "link_length"} and min(reported.values()) > 0
    fixed = oc.Calibrator(read_log(log).setup, config(WARMUP, {}))
    assert fixed.process_noise is None


def test_the_rate_rises_half_way_and_falls_a_tenth_of_the_way():
    """A block ending with no corrections (the likelihood's maximum at a
    rate of 0) moves a risen rate ``FALL_GAIN`` of the way down; one with
    corrections far beyond their covariance ``GAIN`` of the way up to its
    estimate (here the ceiling)."""
    n = 4
    fit = ProcessNoiseFit(np.zeros(n, np.int64), np.full(n, 1e-2), np.array([1e-6, 0, 0, 0]),
                          np.zeros((4, 3)))
    active, slots = np.arange(n), np.arange(n)
    start = Block.start(np.eye(n), 0.0, active, slots[:0], slots)
    quiet = dataclasses.replace(start, V=0.5 * np.eye(n), updates=30)
    assert fit._fitted(0, quiet, 100.0, active).rates[0] == pytest.approx((1 - FALL_GAIN) * 1e-6)
    loud = dataclasses.replace(quiet, D=np.full(n, 10.0))
    ceiling = 1e-2 / 100.0
    assert fit._fitted(0, loud, 100.0, active).rates[0] == pytest.approx(
        1e-6 + GAIN * (ceiling - 1e-6))
