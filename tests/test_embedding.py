"""Embedding in control loops: the fast measurement workspace
equals the reference model, checkpoint/restore continues bit-identically,
and ``latest()`` is safe to read from another thread while ``step()`` runs.
Speed itself is measured in benchmarks/latency.py, never here."""

import copy
import dataclasses
import json
import sys
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.factors.stereo_workspace import FrameWorkspace
from onlinecal.model.config import Config, Scenario
from onlinecal.model.measurement import predict_images
from onlinecal.model.parameters import ParameterSet
from onlinecal.numerics.rotations import exp_so3, left_jacobian
from onlinecal_sim import build_world, stream


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 5e-3, 0.02, 1.0, 3.1])
def test_single_vector_rotations_match_the_batched_ones(rng, scale):
    """The hot path's Rodrigues forms equal scipy's rotation and the batched
    left Jacobian to rounding (1e-14; the batched closed form itself loses
    ~1e-15 to cancellation near t = 1e-3)."""
    v = rng.standard_normal(3)
    v *= scale / np.linalg.norm(v)
    assert np.abs(exp_so3(v) - Rotation.from_rotvec(v).as_matrix()).max() < 1e-14
    assert np.abs(left_jacobian(v) - left_jacobian(v[None])[0]).max() < 1e-14


@pytest.mark.parametrize("name,mount", [("paper_arm", False), ("puma560", False),
                                        ("panda", False), ("panda", True)])
def test_workspace_equals_the_reference_measurement_model(paper_world, rng, name, mount):
    """One kinematics pass from the raw DH arrays gives predict_images of
    ``params.model(e)`` (points, depths, both Jacobians) to rounding, also
    with the mount errors estimated."""
    robot = oc.robots.BUILTIN[name]()
    params = ParameterSet(robot, mount)
    setup = dataclasses.replace(paper_world.setup, robot=robot)
    ws = FrameWorkspace(setup, params)
    scale = robot.reach()
    for _ in range(5):
        e = np.concatenate([rng.normal(0, 1e-2, 2 * robot.n), rng.normal(0, 1e-2 * scale,
                                                                          2 * robot.n)])
        if mount:
            e = np.concatenate([e, rng.normal(0, 1e-2, 3), rng.normal(0, 1e-2 * scale, 3)])
        q = rng.uniform(-np.pi, np.pi, robot.n)
        R = exp_so3(rng.standard_normal(3))
        p = robot.fk(q)[:3, 3] + rng.normal(0, 0.3 * scale, 3)
        columns = np.sort(rng.choice(params.size, size=params.size - robot.n, replace=False))
        uv, depth, H = ws.predict(R, p, q, e, columns)
        arm = params.model(e)
        ref = predict_images(arm, setup.rig, setup.object_points, R, p, q,
                             params.jacobian(arm, q, e))
        assert np.allclose(uv, ref.uv, rtol=1e-12, atol=1e-12 * np.abs(ref.uv).max())
        assert np.allclose(depth, ref.depth, rtol=1e-12)
        assert np.allclose(H[..., :6], ref.H_pose, rtol=1e-10,
                           atol=1e-12 * np.abs(ref.H_pose).max())
        assert np.allclose(H[..., 6:], ref.H_link[..., columns], rtol=1e-10,
                           atol=1e-12 * np.abs(ref.H_link).max())


@pytest.fixture(scope="module")
def paper_200():
    world = build_world(Scenario())
    return world, Config(scenario=world.scenario), list(stream(world, samples=200))


def run(cal, frames):
    for s in frames:
        est = cal.step(s)
    return est


@pytest.mark.parametrize("k", [12, "refit", 100])
def test_restore_continues_bit_identically(paper_200, k):
    """Checkpoint after k frames (12: the first fit of the early window under
    way; "refit": the first frame from 20 on with a refit of the early
    window under way; 100: the plain EKF), restore from the blob alone, run
    to 200: state, covariance and every reported number equal the straight
    run exactly."""
    world, cfg, frames = paper_200
    straight = oc.Calibrator(world.setup, cfg)
    ests = [straight.step(s) for s in frames]
    a = ests[-1]
    if k == "refit":
        k = 1 + [e.deferred for e in ests].index(True, 19)
    first = oc.Calibrator(world.setup, cfg)
    run(first, frames[:k])
    blob = first.checkpoint()
    assert isinstance(blob, bytes)
    doc = json.loads(blob)
    assert doc["format"] == "onlinecal.checkpoint" and doc["version"] == 1
    restored = oc.Calibrator.restore(blob)
    assert restored.latest().frames_used == first.latest().frames_used
    assert restored.latest().deferred == first.latest().deferred == (k != 100)
    b = run(restored, frames[k:])
    fa, fb = straight._filter, restored._filter
    assert np.array_equal(fa.x, fb.x) and np.array_equal(fa.R, fb.R)
    assert np.array_equal(fa.P, fb.P)
    assert np.array_equal(a.covariance, b.covariance)
    assert a.link_errors == b.link_errors and a.link_std == b.link_std
    assert a.motion == b.motion and a.nis == b.nis
    assert (straight.used, straight.nis_sum, straight.rejected) == (restored.used,
                                                                    restored.nis_sum,
                                                                    restored.rejected)


def test_restore_refuses_another_setup_and_names_the_field(paper_200):
    world, cfg, frames = paper_200
    cal = oc.Calibrator(world.setup, cfg)
    run(cal, frames[:12])
    blob = cal.checkpoint()
    other = dataclasses.replace(world.setup, robot=oc.robots.paper_arm().with_errors(
        {"a1": 1.0}))
    with pytest.raises(oc.CheckpointError, match=r"robot\.a\b"):
        oc.Calibrator.restore(blob, other)
    with pytest.raises(oc.CheckpointError, match=r"filter\.std_theta"):
        oc.Calibrator.restore(blob, world.setup,
                              dataclasses.replace(cfg.filter, std_theta=0.1))
    same = oc.Calibrator.restore(blob, world.setup, cfg)
    assert same.latest().link_errors == cal.latest().link_errors


@pytest.mark.parametrize("blob, match", [
    (b"\x80\x04K\x01.", "not JSON"),                     # a pickle is refused, not run
    (b'{"format": "something else"}', "format"),
    (b'{"format": "onlinecal.checkpoint", "version": 99}', "version 99"),
    (b'{"format": "onlinecal.checkpoint", "version": 1}', "malformed"),
])
def test_restore_rejects_bad_blobs_with_a_clear_error(blob, match):
    with pytest.raises(oc.CheckpointError, match=match):
        oc.Calibrator.restore(blob)


def test_latest_is_safe_to_read_while_step_runs():
    """10,000 frames stepped in one thread while another reads latest() in a
    loop, with a 0.1 ms GIL switch interval to force interleaving. Every
    snapshot read must be internally consistent (dict values == the error
    vector, reported 1-sigma == sqrt of the covariance diagonal, read-only
    arrays) and time/frame counts must never go backwards. A static object
    makes 200 simulated frames, replayed with increasing time stamps, valid
    data for 10,000 steps."""
    world = build_world(Scenario(motion_model="static"))
    frames = list(stream(world, samples=200))
    cal = oc.Calibrator(world.setup, Config(scenario=world.scenario))
    names = world.setup.robot.parameter_names
    total = 10_000
    errors, seen = [], set()
    done = threading.Event()

    def reader():
        last_t, last_used = -np.inf, -1
        try:
            while not done.is_set():
                snap = cal.latest()
                if snap is None or snap.covariance is None:
                    continue
                assert snap.t >= last_t and snap.frames_used >= last_used
                last_t, last_used = snap.t, snap.frames_used
                assert not snap.errors.flags.writeable and not snap.covariance.flags.writeable
                assert [snap.link_errors[n] for n in names] == snap.errors.tolist()
                link_rows = [i for i, n in enumerate(snap.state_names) if n in snap.link_std]
                std = np.sqrt(np.diag(snap.covariance)[link_rows])
                assert [snap.link_std[snap.state_names[i]] for i in link_rows] == std.tolist()
                seen.add(snap.frames_used)
        except Exception as e:           # surfaced in the main thread below
            errors.append(e)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for k in range(total):
            s = frames[k % len(frames)]
            cal.step(oc.Sample(k * world.setup.sample_interval, s.q, s.uv_left, s.uv_right))
    finally:
        done.set()
        thread.join()
        sys.setswitchinterval(old)
    assert not errors, errors[0]
    assert cal.used == total and not cal.rejected
    assert len(seen) >= 50, len(seen)           # the reader really ran alongside


def test_bench_command_reports_every_row(capsys):
    """``onlinecal bench`` (tiny: 20 frames, one robot, no batch) prints the
    latency row with its floor ratio and says two_stage is unavailable if so."""
    from onlinecal.cli import main
    from onlinecal_sim.latency import WARMUP, estimator_available
    assert main(["bench", "--frames", "20", "--runs", "1", "--robots", "paper_arm",
                 "--batch-sizes", "", "--vis-frames", "30", "--idle-ms", "0.1"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if "paper_arm" in line and " full " in line)
    median, p99, ratio = float(row.split()[3]), float(row.split()[4]), float(row.split()[8])
    assert 0 < median <= p99 and ratio > 0
    # the whole run from frame 0 (WARMUP warm-up + 20 timed frames): its
    # slowest step bounds every other figure, and falls on one of its frames
    run_max, frame, over, run_p99 = (float(v) for v in row.split()[9:13])
    assert run_max >= p99 and run_max >= run_p99 > 0 and over >= 1 and 0 <= frame < WARMUP + 20
    two = next(line for line in out.splitlines() if "two_stage" in line)
    assert ("not available" in two) != estimator_available("two_stage")
    assert "visualisation overhead per step" in out
    idle = next(line for line in out.splitlines() if line.startswith("after 0.1 ms of sleep"))
    assert "full" in idle and "back to back" in idle


def test_bench_rests_only_under_a_real_time_policy(monkeypatch):
    """Under SCHED_FIFO the bench sleeps ``RT_REST`` (untimed) before each
    calibrator, and within a long run once ``RT_WORK`` seconds have passed
    since its last rest; never under the default policy. A real-time task
    that never sleeps is stopped for 50 ms of every second, which would
    land in a timed step."""
    import os

    from onlinecal_sim import latency
    sleeps = []
    monkeypatch.setattr(latency.time, "sleep", sleeps.append)
    for policy, expected in ((os.SCHED_OTHER, []), (os.SCHED_FIFO, [latency.RT_REST] * 2)):
        monkeypatch.setattr(latency.os, "sched_getscheduler", lambda pid, p=policy: p)
        sleeps.clear()
        latency.rest_if_real_time()
        latency.rest_if_real_time(latency.RT_WORK)       # not due yet
        latency._rested[0] -= latency.RT_WORK
        latency.rest_if_real_time(latency.RT_WORK)       # due
        assert sleeps == expected, policy


def test_control_loop_demo_points_better_once_calibrated():
    """Three simulated seconds of demos/control_loop.py: once the calibrator
    has run (2nd second on), the live-corrected pointing error is under a
    tenth of the nominal one (0.5 deg link errors give tens of mrad; the
    filter's link 1-sigma after 20 frames gives well under one)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "demos" / "control_loop.py"
    spec = importlib.util.spec_from_file_location("control_loop", path)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    cfg = demo.sped_up(oc.load_config(path.parent / "paper.toml"))
    loop = demo.PointingLoop(build_world(cfg.scenario), cfg, seed=0)
    windows = list(loop.run(30))
    nominal = np.median(np.concatenate([w[2][10:] for w in windows[20:]]))
    corrected = np.median(np.concatenate([w[3][10:] for w in windows[20:]]))
    assert windows[-1][1].frames_used == 30
    assert corrected < 0.1 * nominal, (corrected, nominal)


def test_no_kernel_is_compiled_twice(paper_200):
    """Every compiled kernel Python calls has one signature after a run with
    the early refits, a checkpoint and a restore, and a deep copy (a
    read-only constant would come back writable): each other argument layout
    or type would compile again, seconds inside some later step(). (Helpers
    that only kernels call are specialised per call site when the kernel
    compiles, never at run time.)"""
    from onlinecal.estimators import ekf_kernels
    from onlinecal.factors import stereo
    from onlinecal.factors import stereo_workspace as workspace
    from onlinecal.model import dynamics
    from onlinecal.numerics import rotations
    world, cfg, frames = paper_200
    cal = oc.Calibrator(world.setup, cfg)
    run(cal, frames[:100])
    run(oc.Calibrator.restore(cal.checkpoint()), frames[100:])
    run(copy.deepcopy(cal), frames[100:110])
    kernels = [stereo._frame_fault, dynamics._propagate, rotations.exp_vector,
               rotations.left_jacobian_vector, workspace._predict, workspace._innovation,
               ekf_kernels.gated_update, ekf_kernels.predict_covariance,
               ekf_kernels.pin_axis_gauge]
    for f in kernels:
        # none when only kernels loaded from numba's cache call it in this process
        assert len(f.signatures) <= 1, (f.__name__, f.signatures)


@pytest.mark.parametrize("k", [5, 10, 30, 49, 56, 100])
def test_two_stage_restore_continues_bit_identically(paper_200, k):
    """The two-stage estimator's checkpoint (5: buffering; 10: stage 1
    taking the buffered frames; 30: stage 1; 49: the frame before the stage
    switch; 56: the switch's replay under way; 100: both stages) restores
    from the blob alone and continues exactly
    like the straight run; its compiled step kernels keep one signature
    throughout."""
    from onlinecal.estimators.two_stage import filter as two_stage
    from onlinecal.estimators.two_stage import kernels as two_stage_kernels
    from onlinecal.estimators.two_stage import rotation_stage
    world, cfg, frames = paper_200
    fc = dataclasses.replace(cfg.filter, estimator="two_stage")
    straight = oc.Calibrator(world.setup, fc)
    a = run(straight, frames)
    first = oc.Calibrator(world.setup, fc)
    run(first, frames[:k])
    restored = oc.Calibrator.restore(first.checkpoint())
    assert restored.latest().frames_used == first.latest().frames_used
    assert restored.latest().deferred == first.latest().deferred == (k in (10, 56))
    assert (first._filter._behind > 0) == (k == 10)
    b = run(restored, frames[k:])
    fa, fb = straight._filter, restored._filter
    assert np.array_equal(fa.x, fb.x) and np.array_equal(fa.P, fb.P)
    assert np.array_equal(a.covariance, b.covariance)
    assert a.link_errors == b.link_errors and a.link_std == b.link_std
    assert a.motion == b.motion and a.nis == b.nis and a.identifiable == b.identifiable
    assert (straight.used, straight.nis_sum) == (restored.used, restored.nis_sum)
    for f in (two_stage._both_stages, two_stage._translate, rotation_stage._step_from_frames,
              two_stage_kernels.reconstruct, two_stage_kernels.arm_attitude):
        assert len(f.signatures) == 1, (f.__name__, f.signatures)
    # called from Python on restore and at the switch's end only
    assert len(rotation_stage.prev_attitude.signatures) <= 1


def test_snapshot_complete_equals_the_constructor(paper_200):
    """``Snapshot.complete`` (the calibrator's per-step publish) makes the
    same immutable snapshot as the dataclass constructor, deferred fields
    included."""
    from dataclasses import FrozenInstanceError, fields
    from functools import partial

    from onlinecal.estimate import Snapshot
    world, cfg, frames = paper_200
    snap = run(oc.Calibrator(world.setup, cfg), frames[:60])
    given = {f.name: getattr(snap, f.name) for f in fields(Snapshot) if f.name != "extra"}
    given["link_std"] = partial(dict, snap.link_std)            # deferred: made on read
    a, b = Snapshot(**given), Snapshot.complete(**given)
    for f in fields(Snapshot):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert (np.array_equal(va, vb) if isinstance(va, np.ndarray) else va == vb), f.name
    assert b.link_std == snap.link_std and b.extra == {} and b.extra is not a.extra
    assert b.corrected_robot.parameter_vector().tolist() == \
        a.corrected_robot.parameter_vector().tolist()
    with pytest.raises(FrozenInstanceError):
        b.t = 0.0


@pytest.mark.parametrize("estimator", ["full", "two_stage"])
def test_freeze_copies_every_list_a_step_grows(paper_200, estimator):
    """``freeze`` (the undo of a rejected frame) copies only the lists an
    estimator declares in ``lists_in_place``: at every step of a run through
    all stages, each list the estimator holds is declared."""
    from onlinecal.calibrator import freeze
    world, cfg, frames = paper_200
    cal = oc.Calibrator(world.setup, dataclasses.replace(cfg.filter, estimator=estimator))
    for s in frames[:80]:
        cal.step(s)
        f = cal._filter
        lists = {k for k, v in vars(f).items() if isinstance(v, (list, dict, set))}
        assert lists <= set(f.lists_in_place), lists
        state = freeze(f)
        assert all(state[k] is not getattr(f, k) for k in f.lists_in_place)


def _same(a, b) -> bool:
    """Equal as values, recursively (dicts, lists, tuples, arrays exactly)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("estimator", ["full", "two_stage"])
@pytest.mark.parametrize("k", [30, 60])
def test_healthy_copy_is_not_changed_by_later_steps(paper_200, estimator, k):
    """The divergence watch's restart point (``healthy_copy``, the
    estimator's ``state()`` shared, not copied) stays exactly what it was
    through 100 more steps across the stage switch and the refit window, and
    restarting from it continues like the straight run."""
    from onlinecal.calibrator import healthy_copy, restart
    world, cfg, frames = paper_200
    fc = dataclasses.replace(cfg.filter, estimator=estimator)
    cal = oc.Calibrator(world.setup, fc)
    run(cal, frames[:k])
    healthy = healthy_copy(cal._filter)
    reference = copy.deepcopy(healthy)
    run(cal, frames[k:k + 100])
    assert _same(healthy, reference)
    straight = oc.Calibrator(world.setup, fc)
    run(straight, frames[:k + 100])
    again = restart(cal._filter, healthy)
    for s in frames[k:k + 100]:
        again.step(s)
    assert np.array_equal(again.x, straight._filter.x)
    assert np.array_equal(again.P, straight._filter.P)


def test_compiled_pose_test_equals_the_reference(paper_world):
    """The early window's pose test of a stereo frame through the compiled
    kernels (``factors.stereo_pose``) against ``frame_check.ReferencePoseTest``
    (numpy, the reference model): the same verdict and points dropped on
    clean frames and on frames with a point 20 sigma off, and the same ML
    pose to 1e-9 (rounding through a few Gauss-Newton steps)."""
    from onlinecal.estimators import frame_check
    from onlinecal.factors.stereo_pose import StereoPoseTest
    from onlinecal.factors.stereo_workspace import FrameWorkspace
    setup = paper_world.setup
    compiled = StereoPoseTest(setup, FrameWorkspace(setup))
    reference = frame_check.ReferencePoseTest(setup)
    sigma = setup.rig.image_sigma
    for k, s in enumerate(stream(paper_world, samples=12)):
        if k % 2:
            left = s.uv_left.copy()
            left[k % left.shape[0]] += 20 * sigma
            s = oc.Sample(s.t, s.q, left, s.uv_right)
        a = frame_check.check_frame_pose(setup, s, 0.999, None, compiled)
        b = frame_check.check_frame_pose(setup, s, 0.999, None, reference)
        assert a[1:3] == b[1:3] and (k % 2 == 0 or a[2] == 1)
        assert np.allclose(a[3], b[3], rtol=0, atol=1e-9)


#: a fresh process reads the logs (argv: a stereo log, a device log), steps
#: each estimator through its early window and the two-stage switch, and
#: lists every package kernel that gained a signature (compiled or loaded
#: from numba's cache) inside a step. It never imports the simulator, whose
#: own calls would load kernels a user's process loads first in a step.
_LOADS_IN_STEPS = """
import sys
import numba
import onlinecal as oc
from onlinecal.io.logs import read_log
from onlinecal.model.config import Config, FilterConfig

def kernels():
    return {(m, k): len(v.signatures) for m, mod in list(sys.modules.items())
            if m.startswith("onlinecal") for k, v in list(vars(mod).items())
            if isinstance(v, numba.core.registry.CPUDispatcher)}

stereo, device = read_log(sys.argv[1]), read_log(sys.argv[2])
for name, log, estimator in (("full", stereo, "full"), ("two_stage", stereo, "two_stage"),
                             ("device", device, "full")):
    cal = oc.Calibrator(log.setup, Config(filter=FilterConfig(estimator=estimator)))
    before = kernels()
    for s in log.samples():
        cal.step(s)
    after = kernels()
    print(name, sorted(k for k, v in after.items() if v > before.get(k, 0)))
assert not any(m.startswith("onlinecal_sim") for m in sys.modules)
"""


def test_no_step_loads_a_kernel(tmp_path):
    """A kernel compiled or loaded from numba's cache inside a step costs
    5 ms or more there (the slowest step of a control loop's run): the
    calibrator's construction loads every kernel a run's steps call, the
    early window's fits, the two-stage switch and a device's first fit
    included. Run in a fresh process that reads recorded logs, as a user's
    does, where nothing is loaded yet, with numba's cache in place (a
    kernel compiled in the process also gives its callees a signature, so a
    run that compiles is repeated)."""
    import subprocess

    from onlinecal.io.logs import write_device_log
    from onlinecal_sim.cli import write_simulated_log
    from onlinecal_sim.devices import DeviceScenario, build_device_world
    write_simulated_log(Scenario(), tmp_path / "stereo", samples=80)
    world = build_device_world(DeviceScenario(samples=40))
    frames = world.frames()
    write_device_log(tmp_path / "device", world.setup, [f.t for f in frames], world.q,
                     [f.z for f in frames])

    def fresh():
        return subprocess.run([sys.executable, "-c", _LOADS_IN_STEPS, str(tmp_path / "stereo"),
                               str(tmp_path / "device")], capture_output=True, text=True,
                              check=True)

    r = fresh()
    if "compiling" in r.stdout + r.stderr:
        r = fresh()
    out = r.stdout.split("\n")
    assert out[-4:-1] == ["full []", "two_stage []", "device []"], out
