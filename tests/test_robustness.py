"""Robustness: bad frames never raise and never touch the state,
outliers are gated and counted, irregular streams, the divergence watch,
numerics over long runs, bad files. Fast versions of benchmarks/robustness.py."""

import copy
import dataclasses
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.calibrator import REJECTION_REASONS
from onlinecal.estimators.gating import gate_frame, threshold
from onlinecal.estimators.health import HEALTH_STATES
from onlinecal.factors.stereo import point_rows
from onlinecal.model.config import Config, FilterConfig, Scenario, config_from_dict
from onlinecal_sim import build_world, stream
from onlinecal_sim.faults import (
    drop,
    expected_counts,
    fuzz_stream,
    garbage,
    inject,
    jitter,
    outlier_point,
    standard_faults,
)
from onlinecal_sim.study import numerics_watch, truth_for

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


@pytest.fixture(scope="module")
def world():
    return build_world(Scenario())


@pytest.fixture(scope="module")
def frames(world):
    return list(stream(world, samples=40))


@pytest.fixture(scope="module")
def running(world, frames):
    """A calibrator past its initial fit (30 frames) and one still buffering (5)."""
    out = {}
    for k in (5, 30):
        cal = oc.Calibrator(world.setup)
        for s in frames[:k]:
            cal.step(s)
        out[k] = cal
    return out


def state_bytes(cal) -> bytes:
    """The estimator's part of ``cal.checkpoint()`` (everything a step may
    change in it, bit-exact) and the time of the last used frame; the
    calibrator's counters and latest estimate change with a rejection by
    design (it is counted)."""
    doc = json.loads(cal.checkpoint())
    return json.dumps([doc["filter"], doc["calibrator"]["last_t"]], sort_keys=True).encode()


anything = st.one_of(st.none(), st.text(max_size=3), st.booleans(), st.integers(),
                     st.floats(), st.complex_numbers(), st.lists(st.floats(), max_size=5),
                     st.lists(st.lists(st.floats(), max_size=3), max_size=5))


def arrays(shape):
    return st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    min_size=int(np.prod(shape)), max_size=int(np.prod(shape))).map(
        lambda v: np.array(v).reshape(shape))


@st.composite
def bad_frames(draw, frames):
    """A frame with some fields replaced by arbitrary values, arrays of the
    right shape with arbitrary numbers, or a valid frame moved in time."""
    s = draw(st.sampled_from(frames[30:]))
    fields = {"t": s.t + draw(st.sampled_from([-50.0, 0.0, 0.5, 3.0])), "q": s.q,
              "uv_left": s.uv_left, "uv_right": s.uv_right}
    shapes = {"t": (), "q": (3,), "uv_left": (4, 2), "uv_right": (4, 2)}
    for key in draw(st.lists(st.sampled_from(sorted(fields)), max_size=4, unique=True)):
        fields[key] = draw(st.one_of(anything, arrays(shapes[key])))
    if draw(st.integers(0, 9)) == 0:
        return draw(anything)                               # not a Sample at all
    return oc.Sample(**fields)


def check_estimate(est):
    assert isinstance(est.accepted, bool) and est.health in HEALTH_STATES
    assert est.accepted or est.reason in REJECTION_REASONS
    assert all(np.isfinite(v) for v in est.link_errors.values())
    assert all(v is None or (np.isfinite(v) and v > 0) for v in est.link_std.values())


@pytest.mark.parametrize("k", [5, 30], ids=["buffering", "running"])
def test_step_never_raises_and_a_rejected_frame_leaves_the_state_alone(running, frames, k):
    @SETTINGS
    @given(bad_frames(frames))
    def check(sample):
        cal = copy.deepcopy(running[k])
        before = state_bytes(cal)
        est = cal.step(sample)
        check_estimate(est)
        if not est.accepted:
            assert state_bytes(cal) == before
            assert sum(cal.rejected.values()) == sum(running[k].rejected.values()) + 1
    check()


def test_each_reason_is_produced(running, frames, world):
    s = frames[31]
    n, P = 3, 4
    cases = {
        "bad_shape": [None, "frame", oc.Sample(s.t, s.q[:2], s.uv_left, s.uv_right),
                      oc.Sample(s.t, s.q, s.uv_left[:3], s.uv_right),
                      oc.Sample(s.t, s.q, [[0.1, 0.2]] * 3 + [[0.1]], s.uv_right),
                      oc.Sample("1.0", s.q, s.uv_left, s.uv_right),
                      oc.Sample(s.t, s.q.astype(complex), s.uv_left, s.uv_right)],
        "non_finite": [oc.Sample(np.nan, s.q, s.uv_left, s.uv_right),
                       oc.Sample(s.t, np.full(n, np.inf), s.uv_left, s.uv_right),
                       oc.Sample(s.t, s.q, np.full((P, 2), np.inf), s.uv_right)],
        "too_few_points": [oc.Sample(s.t, s.q, np.where(np.arange(P)[:, None] < 2, s.uv_left,
                                                        np.nan), s.uv_right)],
        "time_order": [oc.Sample(frames[29].t, s.q, s.uv_left, s.uv_right)],
        "outlier_frame": [oc.Sample(s.t, s.q, s.uv_left + 0.05, s.uv_right - 0.05)],
        "behind_camera": [oc.Sample(s.t, s.q + np.array([0.0, 0.0, np.pi]), s.uv_left,
                                    s.uv_right)],
    }
    for reason, samples in cases.items():
        for sample in samples:
            cal = copy.deepcopy(running[30])
            est = cal.step(sample)
            assert (est.accepted, est.reason) == (False, reason), (reason, sample)
            assert cal.rejected == {reason: 1}


def test_step_copies_its_input(world, frames):
    """Buffers a caller reuses cannot change frames the calibrator holds."""
    cal = oc.Calibrator(world.setup)
    uvl = np.array(frames[0].uv_left)
    cal.step(oc.Sample(frames[0].t, frames[0].q, uvl, frames[0].uv_right))
    uvl[:] = 0.0
    assert np.array_equal(cal._filter._window[0].uv_left, frames[0].uv_left)


# -- gating -----------------------------------------------------------------

def test_point_rows_follow_the_frame_layout():
    z = np.arange(2 * 3 * 2).reshape(2, 3, 2)      # (camera, point, coordinate)
    y = z.ravel()
    for j, rows in enumerate(point_rows(3)):
        assert np.array_equal(y[rows], np.concatenate([z[0, j], z[1, j]]))


def test_gate_drops_one_gross_point_and_rejects_garbage(rng):
    m, p = 4, 0.9999
    A = rng.standard_normal((4 * m, 4 * m))
    S = A @ A.T / (4 * m) + np.eye(4 * m)
    L = np.linalg.cholesky(S)
    y = L @ rng.standard_normal(4 * m)
    assert gate_frame(y, S, p).dropped == 0
    bad = y.copy()
    bad[point_rows(m)[2, 1]] += 100 * np.sqrt(S[point_rows(m)[2, 1]] [point_rows(m)[2, 1]])
    g = gate_frame(bad, S, p)
    assert g.reason is None and g.keep.tolist() == [True, True, False, True]
    assert g.dof == 12 and g.nis <= threshold(12, p)
    assert gate_frame(y + 50.0, S, p).reason == "outlier_frame"
    assert gate_frame(np.full(4 * m, 1e300), S, p).reason == "outlier_frame"
    assert threshold(4, p) == pytest.approx(chi2.ppf(p, 4))


def test_gate_false_alarm_rate_matches_its_probability(rng):
    """Gaussian innovations: the per-point drop rate is 1 - p (binomial, 5 sigma)."""
    m, p, n = 4, 0.99, 4000
    S = np.eye(4 * m)
    drops = sum(gate_frame(rng.standard_normal(4 * m), S, p).dropped for _ in range(n))
    expected = n * m * (1 - p)
    assert abs(drops - expected) < 5 * np.sqrt(expected)


# -- fault injection -----------------------------------------------------------

def run(world, cfg, frames):
    cal = oc.Calibrator(world.setup, cfg)
    return cal, [cal.step(s) for s in frames]


def normalised_error(world, est):
    names = [n for n in world.setup.robot.parameter_names if est.identifiable[n]]
    truth = truth_for(world, [n for n in world.setup.robot.parameter_names if n not in names])
    return names, np.array([est.link_errors[n] - truth.errors[n] for n in names])


@pytest.mark.parametrize("config, seed", [("paper", 0), ("puma560", 2)])
def test_fault_injection_is_counted_and_costs_little(config, seed):
    """The standard fault mix (``standard_faults``) at N = 300: every fault
    counted under its reason, frame by frame; the faulty run's NEES below
    its 99.9% chi2 quantile and its 1-sigma within 1.5x of the clean run's
    (20% of the frames are gone: sqrt(1 / 0.8) = 1.12x expected)."""
    from pathlib import Path
    cfg = oc.load_config(Path(__file__).resolve().parents[1] / "demos" / f"{config}.toml")
    world = build_world(cfg.scenario)
    clean = list(stream(world, samples=300, noise_seed=seed))
    faulty, faults, origin = inject(clean, standard_faults(world), seed=seed)
    cal, ests = run(world, cfg, faulty)
    expected = expected_counts(faults)
    assert dict(cal.rejected) == ({"outlier_frame": expected["outlier_frame"]}
                                  if expected["outlier_frame"] else {})
    assert cal.points_rejected == expected["points_rejected"]
    by_frame = {}
    for f in faults:
        by_frame.setdefault(f.index, set()).add(f.expect)
    late = []       # taken, then removed by a refit of the early window
    for est, k in zip(ests, origin):
        want = by_frame.get(k, set())
        if "outlier_frame" in want:
            if est.accepted:
                late.append(k)
                assert est.frames_used <= cfg.filter.refit_until, k
            else:
                assert est.reason == "outlier_frame", k
        else:
            assert est.accepted, k
            assert est.points_rejected == ("points_rejected" in want), k
    assert len(late) == cal._filter.late_rejected
    names, err = normalised_error(world, ests[-1])
    nees = err @ np.linalg.solve(cal.link_covariance(names), err)
    assert nees < chi2.ppf(0.999, len(names)), nees
    clean_cal, clean_ests = run(world, cfg, clean)
    ratio = [ests[-1].link_std[n] / clean_ests[-1].link_std[n] for n in names]
    assert max(ratio) < 1.5 and sum(clean_cal.rejected.values()) == 0, ratio


def test_irregular_stream_goes_through_the_actual_dt(world):
    """Jitter of 10% of the interval and 30% frames dropped: every frame
    accepted and the NIS over the run inside its two-sided 99% chi2 band. (A
    nominal dt would miss the object's 0.5 deg of rotation per 10% of a
    second: hundreds of sigma in the image.)"""
    clean = list(stream(world, samples=120, noise_seed=3))
    frames, _faults, _ = inject(clean, [drop(0.3), jitter(world, 0.1)], seed=3)
    assert np.ptp(np.diff([s.t for s in frames])) > 1.0
    cal, ests = run(world, None, frames)
    assert all(e.accepted for e in ests) and cal.points_rejected == 0
    lo, hi = chi2.ppf([0.005, 0.995], cal.nis_dof_sum)
    assert lo < cal.nis_sum < hi, cal.nis_sum / cal.nis_dof_sum


def test_outliers_in_the_initial_window_are_caught(world):
    """Outlier points and garbage among the buffered frames (before the
    filter runs): the per-frame pose test drops or rejects them."""
    clean = list(stream(world, samples=30, noise_seed=4))
    size = 100 * world.setup.rig.image_sigma
    frames, faults, _ = inject(clean, [outlier_point(0.3, size), garbage(0.15, 0.5)], seed=4)
    cal, _ests = run(world, None, frames)
    expected = expected_counts(faults)
    assert expected["outlier_frame"] and expected["points_rejected"]
    assert cal.rejected == {"outlier_frame": expected["outlier_frame"]}
    assert cal.points_rejected == expected["points_rejected"]


def test_joint_glitch_in_the_initial_window_is_removed_by_a_refit(world):
    """A 1-deg joint glitch among the first 10 frames is absorbed by the
    initial fit of 10 frames (23 parameters), so the initial fit screens
    the window (``frame_check.screen_window``): the deletion diagnostics
    single the glitch out, or the filter waits for frames until they do.
    The estimate at N = 30 is consistent (chi2 99.9%)."""
    clean = list(stream(world, samples=40, noise_seed=5))
    q = np.array(clean[4].q)
    q[1] += np.radians(1.0)
    frames = clean[:4] + [oc.Sample(clean[4].t, q, clean[4].uv_left, clean[4].uv_right)]
    cal, ests = run(world, None, frames + clean[5:30])
    assert clean[4].t not in [s.t for s in cal._filter._window]
    assert cal.rejected == {"outlier_frame": 1}
    names, err = normalised_error(world, ests[-1])
    nees = err @ np.linalg.solve(cal.link_covariance(names), err)
    assert nees < chi2.ppf(0.999, len(names)), nees


@pytest.mark.parametrize("k", [5, 30])
def test_overflowing_frames_reach_no_lapack_solve(running, frames, k, capfd):
    """Finite but astronomically large coordinates, joint angles and times,
    in the initial window and in the filter: each frame is used or
    rejected, and nothing reaches LAPACK's SVD or least squares non-finite
    (``onlinecal.numerics.finite``: dgelsd prints "DLASCL ... illegal value" for it
    and may hang on inf)."""
    rng = np.random.default_rng(7)
    s = frames[k]
    capfd.readouterr()
    for exponent in (20, 100, 150, 155, 160, 200, 300, 307):
        big = 10.0 ** exponent
        one = np.zeros((4, 2))
        one[0] = big
        for bad in (oc.Sample(s.t, s.q, s.uv_left, s.uv_right + rng.standard_normal((4, 2)) * big),
                    oc.Sample(s.t, s.q, s.uv_left + one, s.uv_right),
                    oc.Sample(s.t, s.q + rng.standard_normal(3) * big, s.uv_left, s.uv_right),
                    oc.Sample(s.t + big, s.q, s.uv_left, s.uv_right)):
            check_estimate(copy.deepcopy(running[k]).step(bad))
    out, err = capfd.readouterr()
    assert "DLASCL" not in out + err and "illegal" not in out + err, out + err


def test_lapack_guard_refuses_non_finite_input(capfd):
    from onlinecal.model.reconstruction import absolute_orientation
    model = np.eye(3)
    for bad in (np.nan, np.inf):
        with np.errstate(invalid="ignore"), \
                pytest.raises(FloatingPointError, match="absolute_orientation"):
            absolute_orientation(model, np.where(model > 0, bad, 0.0))
    out, err = capfd.readouterr()
    assert out + err == ""


def test_fuzzed_streams_never_crash_or_give_nan(world, frames):
    for seed in range(3):
        cal = oc.Calibrator(world.setup)
        for s in fuzz_stream(frames, np.random.default_rng(seed)):
            check_estimate(cal.step(s))
        assert cal.used + sum(cal.rejected.values()) == 200 and cal.used > 0


# -- divergence watch ------------------------------------------------------------

@pytest.mark.parametrize("recover", [False, True])
def test_divergence_is_reported_and_recovered(world, recover):
    """A corrupted state (a link error moved by 300 sigma, its variance
    shrunk) makes the gate reject the frames: health turns "inconsistent";
    with recover = true the last healthy copy comes back and its estimate
    is again consistent with the truth (chi2 99.9%). The change test is
    off: a jump of one parameter is what it models (test_full_changes.py),
    and this is the watch for what it does not."""
    cfg = dataclasses.replace(FilterConfig(), recover=recover, change_probability=0.0)
    cal = oc.Calibrator(world.setup, cfg)
    fr = list(stream(world, samples=200, noise_seed=6))
    for s in fr[:100]:
        assert cal.step(s).health == "ok"
    f = cal._filter
    k = f.layout.dim + 2
    f.x[k] += 300 * np.sqrt(f.P[k, k])
    f.P[k, :] *= 1e-2
    f.P[:, k] *= 1e-2
    health = [cal.step(s).health for s in fr[100:]]
    assert "inconsistent" in health[:20]
    if recover:
        assert cal.recoveries >= 1 and health[-1] == "ok"
        names, err = normalised_error(world, cal.latest())
        nees = err @ np.linalg.solve(cal.link_covariance(names), err)
        assert nees < chi2.ppf(0.999, len(names))
    else:
        assert cal.recoveries == 0 and health[-1] == "inconsistent"


# -- numerics ------------------------------------------------------------------

def test_covariance_stays_symmetric_positive_definite(paper_world, paper_stream_2000):
    """2,000 steps: min eigenvalue > 0, relative asymmetry < 1e-12, the
    attitude an orthonormal rotation (quaternion unit norm to 1e-12)."""
    worst = numerics_watch(paper_world.setup, paper_stream_2000[0], every=50)
    assert worst["min_eig"] > 0 and worst["asymmetry"] < 1e-12
    assert worst["orthogonality"] < 1e-12 and worst["quaternion_norm"] < 1e-12


# -- config and files --------------------------------------------------------------

KEYS = ["scenario", "filter", "robot", "stereo", "motion", "schedule", "object", "link_errors",
        "initial_std", "process_noise", "samples", "seed", "model", "noise_px", "values",
        "gate_probability", "recover", "health_window", "estimator", "alpha", "a", "theta",
        "points", "velocity", "mount", "quaternion", "bogus"]
values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(),
                                st.text(max_size=4), st.sampled_from(["custom", "static"])),
                      lambda inner: st.one_of(st.lists(inner, max_size=4),
                                              st.dictionaries(st.sampled_from(KEYS), inner,
                                                              max_size=4)),
                      max_leaves=12)


def keys_of(data):
    if isinstance(data, dict):
        for k, v in data.items():
            yield str(k)
            yield from keys_of(v)
    elif isinstance(data, list):
        for v in data:
            yield from keys_of(v)


@SETTINGS
@given(st.dictionaries(st.one_of(st.sampled_from(KEYS), st.integers()), values, max_size=4))
def test_config_from_any_dict_raises_only_config_error_naming_a_key(data):
    try:
        cfg = config_from_dict(data, "fuzz.toml")
    except oc.ConfigError as e:
        msg = str(e)
        assert msg.startswith("fuzz.toml")
        named = [k for k in keys_of(data) if k in msg] + [
            k for k in ("alpha", "a") if f"{k}: is required" in msg]
        assert named, msg
    else:
        assert isinstance(cfg, Config)


@pytest.mark.parametrize("data, message", [
    ({"filter": {"gate_probability": 1.0}}, "gate_probability: must be < 1"),
    ({"filter": {"gate_probability": 0.0}}, "gate_probability: must be positive"),
    ({"filter": {"recover": 1}}, "recover: expected true or false"),
    ({"filter": {"health_window": 1}}, "health_window: must be >= 2"),
    ({"scenario": {"samples": 10 ** 400}}, None),
    ({"scenario": {"stereo": {"noise_px": 10 ** 400}}}, "noise_px: must be finite"),
    ({"scenario": {"motion": {"velocity": [10 ** 400, 0, 0]}}}, "velocity: expected a list"),
    ({3: {}, "x": {}}, "3: unknown key"),
])
def test_robustness_config_keys(data, message):
    if message is None:
        assert config_from_dict(data).scenario.samples == 10 ** 400
        return
    with pytest.raises(oc.ConfigError, match=message):
        config_from_dict(data, "c.toml")


def test_load_config_of_random_bytes_is_a_config_error(tmp_path, rng):
    for k in range(20):
        p = tmp_path / f"r{k}.toml"
        p.write_bytes(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
        with pytest.raises(oc.ConfigError, match=f"r{k}.toml"):
            oc.load_config(p)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    from onlinecal_sim.cli import write_simulated_log
    out = tmp_path_factory.mktemp("robust_log")
    write_simulated_log(Scenario(samples=12), out)
    return out


def _calibrate(capsys, *args):
    from onlinecal.cli import main
    code = main(["calibrate", *map(str, args)])
    err = capsys.readouterr().err
    return code, err


def _bad_log(small_log, tmp_path, case):
    import shutil

    from onlinecal.io.logs import read_log, write_log
    d = tmp_path / "log"
    shutil.copytree(small_log, d)
    setup = d / "setup.toml"
    if case == "missing_key":
        setup.write_text(setup.read_text().replace("image_sigma = ", "# image_sigma = "))
    elif case == "malformed":
        setup.write_text(setup.read_text().replace("[stereo]", "[stereo"))
    elif case == "wrong_type":
        setup.write_text(setup.read_text().replace("focal_length = 1.0", 'focal_length = "1"'))
    elif case == "joints":
        log = read_log(small_log)
        write_log(d, log.setup, log.t, np.c_[log.q, log.q[:, :1]], log.uv_left, log.uv_right)
    elif case == "truncated":
        npz = d / "samples.npz"
        npz.write_bytes(npz.read_bytes()[:-200])
    elif case == "empty":
        log = read_log(small_log)
        write_log(d, log.setup, log.t[:0], log.q[:0], log.uv_left[:0], log.uv_right[:0])
    return d


@pytest.mark.parametrize("case, message", [
    ("missing_key", r"setup.toml \[stereo\] image_sigma: is required but missing"),
    ("malformed", "setup.toml: not valid TOML"),
    ("wrong_type", r"setup.toml \[stereo\] focal_length: expected a number"),
    ("joints", r"samples.npz: array 'q' has shape \[12, 4\], expected \[12, 3\]"),
    ("truncated", "samples.npz: unreadable or truncated"),
    ("empty", "samples.npz: holds no samples"),
])
def test_bad_log_files_exit_2_naming_file_and_key(small_log, tmp_path, capsys, case, message):
    import re
    d = _bad_log(small_log, tmp_path, case)
    code, err = _calibrate(capsys, d, "--out", tmp_path / "r.json")
    assert code == 2 and re.search(message, err), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "r.json").exists()


def test_bad_config_and_output_path_exit_2(small_log, tmp_path, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[filter]\ngate = 0.99\n")
    code, err = _calibrate(capsys, small_log, "--config", cfg, "--out", tmp_path / "r.json")
    assert code == 2 and "cfg.toml [filter] gate: unknown key" in err
    code, err = _calibrate(capsys, small_log, "--out", tmp_path / "no" / "r.json")
    assert code == 2 and f"{tmp_path / 'no'}" in err and len(err.strip().splitlines()) == 1


KILL_MID_WRITE = """
import os, signal, sys
real = os.fdopen
class Half:
    def __init__(self, f): self.f = f
    def __enter__(self): return self
    def __exit__(self, *a): return self.f.__exit__(*a)
    def fileno(self): return self.f.fileno()
    def flush(self): self.f.flush()
    def write(self, data):
        self.f.write(data[: len(data) // 2]); self.f.flush()
        if b'"parameters"' in data[:40]:
            os.kill(os.getpid(), signal.SIGKILL)
        self.f.write(data[len(data) // 2:])
os.fdopen = lambda *a, **k: Half(real(*a, **k))
from onlinecal.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_killed_mid_write_leaves_no_partial_result(small_log, tmp_path):
    """SIGKILL halfway through writing result.json: the previous file is
    intact (or none exists); only a hidden temporary may be left."""
    import json
    import subprocess
    import sys
    out = tmp_path / "result.json"
    for before in (None, '{"old": true}\n'):
        if before is not None:
            out.write_text(before)
        r = subprocess.run([sys.executable, "-c", KILL_MID_WRITE, "calibrate", str(small_log),
                            "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert r.returncode == -9, r.stderr
        if before is None:
            assert not out.exists()
        else:
            assert json.loads(out.read_text()) == {"old": True}
        assert all(p.name.startswith(".result.json.") for p in tmp_path.iterdir()
                   if p.name != "result.json")


def test_a_stream_the_model_cannot_explain_ends_the_early_window():
    """An unmodelled 30 ms camera-to-joint time offset on a moving arm
    (``onlinecal_sim.recording``, exact corners plus 0.3 px noise): no fit
    of the early window explains the frames, so every frame beyond the
    gate would wait for the next fit. The window still closes by
    DEFER_FACTOR x refit_until frames; from then on those frames are
    rejected and the health watch reports the filter inconsistent, not a
    silent "ok". Without the offset the same recording is all used."""
    from onlinecal.estimators.full.schedule import DEFER_FACTOR
    from onlinecal_sim.recording import record
    for offset in (0.0, 0.03):
        rec = record(Config().scenario, 200, time_offset=offset)
        t, q, _, _, pixels = rec.log_arrays(0.3)
        cal = oc.Calibrator(rec.world.setup)
        health = [cal.step(oc.Sample(t[k], q[k], pixels=pixels[k])).health
                  for k in range(t.size)]
        assert not cal.filter._window
        if offset == 0.0:
            assert cal.used == t.size and health[-1] == "ok"
        else:
            assert t.size > DEFER_FACTOR * Config().filter.refit_until
            assert cal.rejected["outlier_frame"] > 0 and health[-1] == "inconsistent"
