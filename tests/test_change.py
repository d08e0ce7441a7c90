"""The change test (onlinecal.estimators.change) and the device filter's
answer to a knock: the GLR statistics against a brute-force augmented fit,
a knocked joint offset detected, named and sized, no alarm on a steady
arm, a gross outlier kept an outlier, and checkpoint/restore across a
knock."""

import dataclasses
import json

import numpy as np
import pytest
from clirun import run_cli
from restore import stepped_twins
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.estimators.change import CONFIRM, best_jump, change_threshold, jump_statistics
from onlinecal.io.result import RunSummary, result_dict
from onlinecal.model.config import config_from_dict
from onlinecal_sim.devices import DeviceScenario, build_device_world

KNOCK = np.radians(0.2)           # the knock: 0.2 degree on one joint offset
AT = 60                           # at frame (and second: sample interval 1 s)


def test_statistics_match_the_augmented_least_squares_fit():
    """l, d, std and the old value's shift of every (onset, parameter)
    against the fit with the jump as one more regressor (prior: identity
    information)."""
    rng = np.random.default_rng(3)
    k, W, m = 4, 5, 3
    A = [rng.normal(size=(m, k)) for _ in range(W)]
    y = [rng.normal(size=m) for _ in range(W)]
    X = np.vstack(A)
    info = np.eye(k) + X.T @ X
    P = np.linalg.inv(info)
    x0 = P @ (X.T @ np.concatenate(y))
    r = [yi - Ai @ x0 for Ai, yi in zip(A, y)]
    h = jump_statistics(A, r, P)
    for o in range(W):
        for j in range(k):
            u = np.concatenate([np.zeros(m * o), np.concatenate([Ai[:, j] for Ai in A[o:]])])
            Z = np.column_stack([X, u])
            N = np.zeros((k + 1, k + 1))
            N[:k, :k] = np.eye(k)
            N += Z.T @ Z
            sol = np.linalg.solve(N, Z.T @ np.concatenate(y))
            cov = np.linalg.inv(N)
            assert h.size[o, j] == pytest.approx(sol[k], rel=1e-9)
            assert h.std[o, j] == pytest.approx(np.sqrt(cov[k, k]), rel=1e-9)
            assert h.shift[o, j] == pytest.approx(sol[j] - x0[j], rel=1e-9, abs=1e-12)
            gain = np.sum((np.concatenate(y) - X @ x0) ** 2) + x0 @ x0 \
                - np.sum((np.concatenate(y) - Z @ sol) ** 2) - sol[:k] @ sol[:k]
            assert h.l[o, j] == pytest.approx(gain, rel=1e-9)
    assert h.rows == m * W and np.array_equal(h.frames, np.arange(W, 0, -1))


def test_threshold_is_bonferroni_over_the_candidates():
    assert change_threshold(1e-4, 400) == pytest.approx(chi2.isf(2.5e-7, 1))
    assert change_threshold(0.0, 400) == np.inf


def test_a_gross_outlier_is_not_a_change():
    rng = np.random.default_rng(0)
    A = [rng.normal(size=(6, 5)) for _ in range(3)]
    r = [rng.normal(size=6) for _ in range(2)] + [50 * rng.normal(size=6)]
    h = jump_statistics(A, r, np.eye(5) * 1e-2)
    assert h.l.max() > change_threshold(1e-4, h.l.size)
    assert best_jump(h, 1e-4, 0.9999) is None
    # one frame off along one parameter's column: an outlier as much as a change
    r[-1] = 50 * A[-1][:, 2] + rng.normal(size=6)
    assert best_jump(jump_statistics(A, r, np.eye(5) * 1e-2), 1e-4, 0.9999) is None
    r[-2] = 50 * A[-2][:, 2] + rng.normal(size=6)
    jump = best_jump(jump_statistics(A, r, np.eye(5) * 1e-2), 1e-4, 0.9999)
    assert (jump.onset, jump.parameter) == (1, 2) and jump.separated


def knocked_world(seed, parameter="theta3", samples=AT + 20, size=KNOCK):
    return build_device_world(DeviceScenario(samples=samples, seed=seed,
                                             knocks=((float(AT), parameter, size),)))


@pytest.mark.parametrize("seed, parameter", [(0, "theta3"), (1, "theta2"), (2, "theta5")])
def test_a_knocked_joint_offset_is_detected_named_and_sized(seed, parameter):
    """Detected within 10 frames of the knock, the right joint named, the
    jump within 3 sigma of the truth (a 0.2 degree knock moves the tool by
    millimetres, the pose noise is 0.1 mm: the second knocked frame fires
    the test). 3 sigma per seed: one seed in 20 lies beyond 2 sigma by
    design (seed 2's jump is at -2.2 sigma); benchmarks/drift.py measures
    the 2-sigma rate, 48/50."""
    world = knocked_world(seed, parameter)
    cal = oc.Calibrator(world.setup)
    steps = [cal.step(f) for f in world.frames()]
    changed = [k for k, est in enumerate(steps) if est.health == "changed"]
    assert len(changed) == 1 and AT + CONFIRM - 1 <= changed[0] < AT + 10
    change = steps[changed[0]].change
    assert change["parameters"] == [parameter] and change["frame"] == AT
    assert abs(change["size"][parameter] - KNOCK) < 3 * change["std"][parameter]
    assert cal.changes == [change]
    assert all(est.accepted for est in steps[changed[0]:])
    truth = world.truth_errors()[-1] - world.true_errors + world.gauge_errors
    k = world.setup.parameters().names.index(parameter)
    final = steps[-1]
    assert abs(final.link_errors[parameter] - truth[k]) < 3 * final.link_std[parameter]


def test_no_false_alarm_on_a_steady_arm():
    """300 steady frames at the default change_probability 1e-4: at most
    0.03 false alarms expected (the Bonferroni bound), so none on this seed."""
    world = build_device_world(DeviceScenario(samples=300, seed=4))
    cal = oc.Calibrator(world.setup)
    assert not any(cal.step(f).health == "changed" for f in world.frames())
    assert cal.changes == []


def test_no_test_at_zero_probability():
    world = knocked_world(0)
    cfg = dataclasses.replace(oc.Config().filter, change_probability=0.0)
    cal = oc.Calibrator(world.setup, cfg)
    assert not any(cal.step(f).health == "changed" for f in world.frames())


@pytest.mark.parametrize("value, message", [(-1e-4, "must not be negative"),
                                            (1.0, "must be < 1")])
def test_bad_change_probability_names_the_key(value, message):
    with pytest.raises(oc.ConfigError, match=f"change_probability: {message}"):
        config_from_dict({"filter": {"change_probability": value}})


@pytest.mark.parametrize("split", [AT - 3, AT + 1, AT + 4])
def test_checkpoint_restore_is_bit_identical_across_a_knock(split):
    world = knocked_world(0, samples=AT + 12)
    a, pairs = stepped_twins(world.setup, world.frames(), split)
    for x, y in pairs:
        assert x.health == y.health and x.change == y.change and x.accepted == y.accepted
        assert np.array_equal(x.errors, y.errors)
        assert np.array_equal(x.covariance, y.covariance)
    assert len(a.changes) == 1


def test_result_lists_the_changes():
    world = knocked_world(1, "theta2", samples=AT + 3)
    cal = oc.Calibrator(world.setup)
    for f in world.frames():
        est = cal.step(f)
    run = RunSummary(used=cal.used, rejected=cal.rejected, points_rejected=0,
                     nis_sum=cal.nis_sum, nis_dof_sum=cal.nis_dof_sum, frame_dof=6,
                     changes=cal.changes)
    out = result_dict(est, run, estimator="device")
    assert json.loads(json.dumps(out))["changes"] == cal.changes
    assert [c["parameters"] for c in out["changes"]] == [["theta2"]]


def test_the_command_line_reports_a_knock(tmp_path):
    (tmp_path / "knock.toml").write_text(
        '[scenario.robot]\nmodel = "panda"\n'
        f'[[scenario.knock]]\nat = {float(AT)}\nparameter = "theta4"\nsize = {KNOCK}\n')
    r = run_cli("simulate", "--measurement", "pose", "--config", "knock.toml", "--samples",
                str(AT + 5), "--out", "log", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli("calibrate", "log", "--out", "result.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    changes = json.loads((tmp_path / "result.json").read_text())["changes"]
    assert [(c["parameters"], c["frame"]) for c in changes] == [(["theta4"], AT)]
    (tmp_path / "bad.toml").write_text('[scenario.drift.warmup]\ntheta9 = 0.001\n')
    r = run_cli("simulate", "--measurement", "pose", "--config", "bad.toml", "--out", "w",
                cwd=tmp_path)
    assert r.returncode == 2 and "[scenario.drift.warmup] theta9: unknown parameter" in r.stderr


@pytest.mark.parametrize("second", ["theta5", "theta3"])
def test_two_knocks_are_two_changes(second):
    """A second knock, on another joint or the same one, is found and
    sized like the first; the estimate follows both."""
    knocks = ((40.0, "theta3", KNOCK), (70.0, second, -KNOCK))
    world = build_device_world(DeviceScenario(samples=90, seed=6, knocks=knocks))
    cal = oc.Calibrator(world.setup)
    for f in world.frames():
        est = cal.step(f)
    assert [(c["parameters"], c["frame"]) for c in cal.changes] == \
        [(["theta3"], 40), ([second], 70)]
    for c, (_, name, size) in zip(cal.changes, knocks):
        assert abs(c["size"][name] - size) < 3 * c["std"][name]
    names = world.setup.parameters().names
    truth = world.truth_errors()[-1] - world.true_errors + world.gauge_errors
    for name in {"theta3", second}:
        k = names.index(name)
        assert abs(est.link_errors[name] - truth[k]) < 3 * est.link_std[name]


def test_two_joints_knocked_at_once_are_two_changes():
    """theta3 and theta5 knocked together: no single jump explains the
    frames, so the second knocked frame names the likelier one (its size
    absorbing some of the other's), the next the other; both estimates
    then follow the truth."""
    knocks = ((float(AT), "theta3", KNOCK), (float(AT), "theta5", KNOCK))
    world = build_device_world(DeviceScenario(samples=AT + 40, seed=0, knocks=knocks))
    cal = oc.Calibrator(world.setup)
    for f in world.frames():
        est = cal.step(f)
    assert sorted(c["parameters"][0] for c in cal.changes) == ["theta3", "theta5"]
    assert all(c["frame"] == AT for c in cal.changes)
    names = world.setup.parameters().names
    truth = world.truth_errors()[-1] - world.true_errors + world.gauge_errors
    for name in ("theta3", "theta5"):
        assert abs(est.link_errors[name] - truth[names.index(name)]) < 3 * est.link_std[name]


def test_the_change_frame_is_the_log_index_with_bad_frames_between():
    """Frames the calibrator rejects (a NaN pose) before the knock and
    between the knock and its detection still count in the log index the
    change reports."""
    world = knocked_world(3, "theta4")
    frames = world.frames()
    for k in (AT - 1, AT + 1):
        frames[k] = dataclasses.replace(frames[k], z=np.full((4, 4), np.nan))
    cal = oc.Calibrator(world.setup)
    for f in frames:
        cal.step(f)
    assert [(c["parameters"], c["frame"]) for c in cal.changes] == [(["theta4"], AT)]
    assert cal.rejected["non_finite"] == 2


def test_a_drifting_joint_offset_is_followed_step_by_step():
    """theta3 drifting at 1e-5 rad/s (the device estimator has no process
    noise): the test names theta3 every time its accumulated change is
    worth a jump, and only theta3."""
    world = build_device_world(DeviceScenario(samples=300, seed=0,
                                              drift_rate=(("theta3", 1e-5),)))
    cal = oc.Calibrator(world.setup)
    assert all(cal.step(f).accepted for f in world.frames())
    assert len(cal.changes) >= 3
    assert {c["parameters"][0] for c in cal.changes} == {"theta3"}
    assert all(c["size"]["theta3"] > 0 for c in cal.changes)
