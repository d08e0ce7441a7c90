"""``[scenario] poses``: under "active" the simulated arm visits the
configurations ``Calibrator.suggest`` picks (a camera stream, a device
log); under "random" the schedule is the one without the key, bit for bit;
a bad value is one line naming the file, the key and the choices."""

import dataclasses

import numpy as np
import pytest
from clirun import run_cli

import onlinecal as oc
from onlinecal.estimators.planning import MIN_BUFFERED
from onlinecal.model.config import Scenario
from onlinecal_sim import devices
from onlinecal_sim.scenario import build_world
from onlinecal_sim.stream import aimed, stream


@pytest.mark.parametrize("line, message", [
    ('poses = "best"', r"\[scenario\] poses: 'best' is not one of \['random', 'active'\]"),
    ("pose_candidates = 0", r"\[scenario\] pose_candidates: must be >= 1"),
    ('pose_criterion = "best"',
     r"\[scenario\] pose_criterion: 'best' is not one of \['information', 'trace'\]"),
])
def test_bad_value_names_file_and_key(tmp_path, line, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"[scenario]\n{line}\n")
    with pytest.raises(oc.ConfigError, match=f"^{path}.*{message}"):
        oc.load_config(path)
    r = run_cli("simulate", "--config", str(path), "--out", "log", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(path) in r.stderr and f"[scenario] {line.split()[0]}:" in r.stderr


def test_active_bag_is_refused(tmp_path):
    path = tmp_path / "active.toml"
    path.write_text('[scenario]\nposes = "active"\n')
    r = run_cli("simulate", "--config", str(path), "--bag", "--out", "out", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "poses" in r.stderr and not (tmp_path / "out").exists()


def _schedule_rng(seed):
    """The stream's schedule generator (the first of the seed's two streams)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0])


def test_random_is_the_schedule_bit_for_bit():
    """Camera stream: "random" gives the frames of a scenario without the
    key, each configuration the schedule's aimed draw; device log: the
    uniform draws after the true errors."""
    s = Scenario(samples=6, seed=2)
    world = build_world(s)
    keyless = list(stream(world))
    frames = list(stream(build_world(dataclasses.replace(s, poses="random"))))
    rng = _schedule_rng(2)
    for k, (a, b) in enumerate(zip(keyless, frames)):
        assert np.array_equal(a.q, b.q) and np.array_equal(a.images, b.images)
        assert np.array_equal(b.q, aimed(world, k * s.sample_interval, rng))
    d = devices.DeviceScenario(robot="panda", kind="position", samples=8, seed=5)
    w = devices.build_device_world(d)
    rng = np.random.default_rng(5)
    devices._true_errors(d, w.setup.parameters(), rng)
    assert np.array_equal(w.q, rng.uniform(-d.joint_range, d.joint_range, (8, 7)))


def test_active_camera_stream_visits_the_suggested_configurations():
    """The paper scenario, the object rotating: the first frames (before
    the planner can plan) are the pool's first candidate, every later one
    (before the first fit too) the one an independent calibrator stepped
    with the same frames suggests from the same pool under the scenario's
    criterion; the stream steps the planner with every frame."""
    s = Scenario(samples=14, seed=1, poses="active", pose_candidates=4)
    world = build_world(s)
    planner = oc.Calibrator(world.setup)
    checker = oc.Calibrator(world.setup)
    rng = _schedule_rng(1)
    picked = []
    for k, frame in enumerate(stream(world, planner=planner)):
        pool = np.array([aimed(world, k * s.sample_interval, rng) for _ in range(4)])
        i = checker.suggest(pool, criterion=s.pose_criterion).indices[0] \
            if checker.can_suggest() else 0
        assert checker.can_suggest() == (k >= MIN_BUFFERED)
        assert np.array_equal(frame.q, pool[i])
        picked.append(i)
        assert checker.step(frame).accepted
        assert planner.latest().t == frame.t
    assert planner.used == 14 and checker.motion_point() is not None
    assert any(i != 0 for i in picked[MIN_BUFFERED:checker.filter.identify_after]), picked
    assert any(i != 0 for i in picked[checker.filter.identify_after:]), picked


def test_active_device_log_visits_the_suggested_configurations():
    """Position device on the panda: each configuration is the one a
    calibrator stepped with ``frames()`` so far suggests from the frame's
    pool under the scenario's criterion, and ``frames()`` are the frames
    the loop measured (same noise)."""
    d = devices.DeviceScenario(robot="panda", kind="position", samples=12, seed=3,
                               poses="active", pose_candidates=20)
    w = devices.build_device_world(d)
    rng = np.random.default_rng(3)
    devices._true_errors(d, w.setup.parameters(), rng)
    cal = oc.Calibrator(w.setup)
    frames = w.frames()
    random_q = devices.build_device_world(dataclasses.replace(d, poses="random")).q
    for k, f in enumerate(frames):
        pool = rng.uniform(-d.joint_range, d.joint_range, (20, 7))
        pick = cal.suggest(pool, k=1, criterion=d.pose_criterion)
        assert np.array_equal(w.q[k], pool[pick.indices[0]]) and np.array_equal(f.q, w.q[k])
        assert cal.step(f).accepted
    assert not np.array_equal(w.q, random_q)


def test_active_simulate_command_writes_the_log(tmp_path):
    """``onlinecal simulate`` with ``poses = "active"``: a log of the
    suggested configurations (its joints differ from the random log's), with
    its truth."""
    path = tmp_path / "active.toml"
    path.write_text('[scenario]\nposes = "active"\npose_candidates = 3\n')
    for name, config in (("active", str(path)), ("random", None)):
        args = ["--config", config] if config else []
        r = run_cli("simulate", *args, "--samples", "13", "--out", name, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    from onlinecal.io.logs import read_log
    active, random_log = read_log(tmp_path / "active"), read_log(tmp_path / "random")
    assert active.q.shape == random_log.q.shape and len(active.q) == 13
    assert np.array_equal(active.q[:1], random_log.q[:1])      # the first candidate
    assert not np.array_equal(active.q[-1], random_log.q[-1])


def test_active_demo_records_the_chosen_pose_and_predicted_vs_reached(tmp_path):
    """``onlinecal demo`` of an active scenario: from the first suggestion
    (the third frame) on, every frame's recording holds the candidates' and
    the chosen tool position and the pick's gain; from the frame that ends
    the first fit on (the first with a reached 1-sigma), per identifiable
    parameter the reached 1-sigma over the predicted one, within the 10%
    the prediction promises (the first of them predicted before the fit)."""
    from rrd import read_rrd

    from onlinecal_sim.demo import run_demo
    cfg = oc.Config(scenario=Scenario(samples=16, seed=1, poses="active", pose_candidates=3))
    r = run_demo(cfg, rrd=tmp_path / "a.rrd")
    rec = read_rrd(tmp_path / "a.rrd")
    picks = sorted(rec["/active/gain"]["samples"])
    assert picks == list(range(picks[0], 16)) and len(picks) >= 3
    assert picks[0] == MIN_BUFFERED
    for path in ("/world/active/candidates", "/world/active/chosen"):
        assert sorted(rec[path]["samples"]) == picks, path
    names = [n for n, ident in r.estimate.identifiable.items() if ident]
    ratios = {n: rec[f"/active/ratio/{n}"] for n in names}
    first_fit = min(min(e["samples"]) for e in ratios.values())
    assert MIN_BUFFERED < first_fit < picks[-1]
    for n, e in ratios.items():
        assert sorted(e["samples"]) == [k for k in picks if k >= first_fit], n
        values = np.ravel(e["values"])
        assert np.all(np.abs(values - 1) < 0.10), (n, values)
    assert any(np.ptp(np.ravel(e["values"])) > 0 for e in ratios.values())


def test_device_simulate_command_takes_the_poses_of_the_config(tmp_path):
    """``onlinecal simulate --measurement position --config FILE``: the
    log's joints are the active device world's."""
    path = tmp_path / "active.toml"
    path.write_text('[scenario]\nposes = "active"\npose_candidates = 5\n')
    r = run_cli("simulate", "--measurement", "position", "--config", str(path), "--samples",
                "12", "--out", "log", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    from onlinecal.io.logs import read_log
    want = devices.build_device_world(devices.DeviceScenario(
        kind="position", samples=12, poses="active", pose_candidates=5)).q
    assert np.array_equal(read_log(tmp_path / "log").q, want)
