"""Next-best configurations (``Calibrator.suggest``) on a simulated
position device on the panda: the gain is the log-det formula, greedy
comes close to an exchange-refined design, the predicted 1-sigma is what
the filter reports after the picked frames, and infeasible candidates are
never picked."""

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.factors.device import DeviceFactor
from onlinecal_sim.devices import DeviceScenario, build_device_world

SCENARIO = DeviceScenario(robot="panda", kind="position", samples=45, seed=3)


@pytest.fixture(scope="module")
def world():
    return build_device_world(SCENARIO)


def _calibrator(world, frames):
    cal = oc.Calibrator(world.setup)
    for f in frames:
        cal.step(f)
    return cal


@pytest.fixture(scope="module")
def started(world):
    """A calibrator past its first fit (45 frames; it fits at 40)."""
    cal = _calibrator(world, world.frames(0))
    assert cal.filter.P is not None
    return cal


def _candidates(n, K=200, seed=11):
    return np.random.default_rng(seed).uniform(-SCENARIO.joint_range, SCENARIO.joint_range,
                                               (K, n))


def _whitened_jacobian(world, cal, q):
    """Independently of the planner: the factor's Jacobian over the
    filter's estimated parameters, divided by the known sigma."""
    f = cal.filter
    H = DeviceFactor(world.setup).jacobian(f.e, q)[:, :, f.active]
    return H / SCENARIO.sigma_position


def _design_gain(P0_inv, H, design) -> float:
    """Information gain of a design, nats: 1/2 log det(M) / det(P0^-1),
    M = P0^-1 + sum H^T H (the D-criterion relative to the state now)."""
    M = P0_inv + sum(H[i].T @ H[i] for i in design)
    return 0.5 * (np.linalg.slogdet(M)[1] - np.linalg.slogdet(P0_inv)[1])


def _exchange(P0_inv, H, design) -> list:
    """Fedorov-style exchange: swap a design point for a candidate while
    any swap raises the criterion; returns the refined design."""
    design = list(design)
    best = _design_gain(P0_inv, H, design)
    improved = True
    while improved:
        improved = False
        for slot in range(len(design)):
            for c in range(H.shape[0]):
                if c in design:
                    continue
                trial = design[:slot] + [c] + design[slot + 1:]
                g = _design_gain(P0_inv, H, trial)
                if g > best + 1e-9:
                    design, best, improved = trial, g, True
    return design


def test_gain_is_the_log_det_formula(world, started):
    q = _candidates(world.setup.robot.n)
    H = _whitened_jacobian(world, started, q)
    P = started.filter.P
    R_half = np.eye(3)                       # whitened: R^-1/2 applied to H
    expected = np.array([0.5 * np.log(np.linalg.det(R_half + h @ P @ h.T)) for h in H])
    one = started.suggest(q, k=1)
    assert one.indices[0] == np.argmax(expected)
    assert one.gain[0] == pytest.approx(expected.max(), rel=1e-9)
    # k = 3: each later gain against the information-form posterior of the picks before
    three = started.suggest(q, k=3)
    assert three.indices[0] == one.indices[0]
    info = np.linalg.inv(P)
    for j, (i, g) in enumerate(zip(three.indices, three.gain)):
        Pj = np.linalg.inv(info)
        gains = np.array([0.5 * np.log(np.linalg.det(np.eye(3) + h @ Pj @ h.T)) for h in H])
        gains[three.indices[:j]] = -np.inf
        assert i == np.argmax(gains)
        assert g == pytest.approx(gains[i], rel=1e-9)
        info = info + H[i].T @ H[i]
    assert np.all(np.diff(three.gain) <= 0)


def test_greedy_reaches_the_exchange_design(world, started):
    """10 picks of 200: greedy's D-criterion (information gain over the
    state now) is at least 0.95 of the better exchange-refined design
    (from greedy's picks and from a random design), and above a random
    design's."""
    q = _candidates(world.setup.robot.n)
    H = _whitened_jacobian(world, started, q)
    P0_inv = np.linalg.inv(started.filter.P)
    pick = started.suggest(q, k=10)
    greedy = _design_gain(P0_inv, H, pick.indices)
    assert greedy == pytest.approx(pick.gain.sum(), rel=1e-9)
    random = list(np.random.default_rng(5).choice(len(q), 10, replace=False))
    refined = max(_design_gain(P0_inv, H, _exchange(P0_inv, H, d))
                  for d in (pick.indices, random))
    assert greedy >= 0.95 * refined
    assert greedy > _design_gain(P0_inv, H, random)


def _replay(world, q, noise_seed, t0):
    """Measurements at configurations q, one frame interval apart after t0,
    drawn as the simulator draws them."""
    times = t0 + world.setup.sample_interval * np.arange(1, len(q) + 1)
    return world.measurements(q, times, np.random.default_rng(noise_seed))


@pytest.mark.parametrize("start_frames, picks", [(45, 10), (0, 45)])
def test_prediction_is_honest(world, start_frames, picks):
    """After the picked frames the filter reports the predicted 1-sigma to
    within 10%, continuing a log and from scratch (where the prediction
    includes the first fit's gauge), and so does the tool RMS over the
    candidates."""
    frames = world.frames(0)[:start_frames]
    cal = _calibrator(world, frames)
    q = _candidates(world.setup.robot.n)
    pick = cal.suggest(q, k=picks)
    t0 = frames[-1].t if frames else 0.0
    for f in _replay(world, q[pick.indices], 7, t0):
        assert cal.step(f).accepted
    reported = cal.latest().link_std
    assert set(pick.predicted_std) == {n for n, s in reported.items() if s is not None}
    ratio = np.array([reported[n] / s for n, s in pick.predicted_std.items()])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    # the tool RMS over the candidates, from the filter's covariance now
    f = cal.filter
    J = DeviceFactor(world.setup).jacobian(f.e, q)[:, :, f.active]
    rms = np.sqrt(np.mean(np.einsum("kmi,ij,kmj->k", J, f.P, J)))
    assert pick.predicted_tool_rms.shape == (picks,)
    assert np.all(np.diff(pick.predicted_tool_rms) <= 0)
    assert abs(rms / pick.predicted_tool_rms[-1] - 1) < 0.10


@pytest.mark.parametrize("start_frames, picks", [(30, 10), (0, 30)])
def test_pose_device_prediction_is_honest(start_frames, picks):
    """The same for a pose sensor on the flange (34 identifiable; it fits at 20)."""
    import dataclasses
    world = build_device_world(dataclasses.replace(SCENARIO, kind="pose", samples=30))
    frames = world.frames(0)[:start_frames]
    cal = _calibrator(world, frames)
    q = _candidates(world.setup.robot.n)
    pick = cal.suggest(q, k=picks)
    for f in _replay(world, q[pick.indices], 7, frames[-1].t if frames else 0.0):
        assert cal.step(f).accepted
    reported = cal.latest().link_std
    assert len(pick.predicted_std) == 34
    ratio = np.array([reported[n] / s for n, s in pick.predicted_std.items()])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


def test_infeasible_never_picked_and_state_unchanged(world, started):
    """Candidates outside the joint limits or not finite are never picked,
    each named and counted by its reason; suggest leaves the state as it is."""
    from onlinecal.estimators.planning import NOT_FINITE, OUTSIDE_LIMITS
    n = world.setup.robot.n
    q = _candidates(n, K=60)
    q[3, 2] = np.nan
    q[4, 0] = np.inf
    limits = (-np.ones(n), np.ones(n))
    inside = (np.abs(q) <= 1.0).all(axis=1)
    before = started.checkpoint()
    pick = started.suggest(q, k=5, limits=limits)
    assert started.checkpoint() == before
    assert np.array_equal(pick.feasible, inside)
    assert inside[pick.indices].all()
    assert pick.infeasible == {NOT_FINITE: 2, OUTSIDE_LIMITS: int((~inside).sum()) - 2}
    assert list(pick.reasons[[3, 4]]) == [NOT_FINITE] * 2 and set(pick.reasons[inside]) == {""}
    free = started.suggest(q, k=1)
    assert not free.feasible[[3, 4]].any() and free.feasible.sum() == 58
    assert free.infeasible == {NOT_FINITE: 2}
    # fewer feasible than k: only those
    few = started.suggest(q[:8], k=8, limits=limits)
    assert sorted(few.indices) == list(np.flatnonzero(inside[:8]))
    with pytest.raises(ValueError, match="candidates must be"):
        started.suggest(q[:, :3])


def test_travel_weight_trades_gain_for_distance(world, started):
    """A heavy travel weight picks the candidate nearest ``current``."""
    q = _candidates(world.setup.robot.n)
    here = q[17] + 0.01
    pick = started.suggest(q, k=1, travel_weight=1e6, current=here)
    assert pick.indices[0] == 17


# -- cameras: a static object (the paper arm and object, 40 frames) ------------

def _camera_case(pixel_cameras):
    from onlinecal.model.config import Scenario
    from onlinecal_sim.scenario import build_world
    from onlinecal_sim.stream import stream
    s = Scenario(motion_model="static", samples=40, seed=1, pixel_cameras=pixel_cameras)
    world = build_world(s)
    frames = list(stream(world))
    return s, world, frames


def _truly_visible(world, t, q) -> int:
    """Points the true arm's pixel cameras see inside the image (in front,
    within [0, width) x [0, height)) in any camera."""
    pose = world.object_pose(t)
    X = world.setup.object_points @ pose[:3, :3].T + pose[:3, 3]
    T = world.true_robot.fk(q)
    X_rig = (X - T[:3, 3]) @ T[:3, :3]
    uv = world.setup.rig.project(X_rig)
    seen = np.zeros(len(X), bool)
    for cam, (u, v) in zip(world.setup.rig.cameras, np.moveaxis(uv, -1, 1)):
        Y = (X_rig - cam.pose[:3, 3]) @ cam.pose[:3, :3]
        seen |= (Y[:, 2] > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return int(seen.sum())


@pytest.mark.parametrize("pixel_cameras", [0, 2], ids=["stereo", "pixels"])
def test_camera_prediction_is_honest(pixel_cameras):
    """A static object: 10 picks of 40 aimed and 40 uniformly random
    configurations, replayed through the simulator's noise, leave the
    filter at the predicted 1-sigma within 10%; the state is not changed by
    suggest; a bad row is infeasible (not finite); pixel cameras (512 px
    images) see the object from few of the random configurations, and
    exactly those (by the true geometry) are feasible, the others counted
    as seeing too few points."""
    from onlinecal.estimators.planning import NOT_FINITE, TOO_FEW_VISIBLE
    from onlinecal_sim.stream import aimed, noise_free_images
    s, world, frames = _camera_case(pixel_cameras)
    cal = oc.Calibrator(world.setup)
    with pytest.raises(ValueError, match="needs 3 frames first"):
        cal.suggest(np.zeros((1, world.setup.robot.n)))
    for f in frames:
        cal.step(f)
    rng = np.random.default_rng(4)
    n = world.setup.robot.n
    aimed_q = [aimed(world, 0.0, rng) for _ in range(40)]
    q = np.vstack([aimed_q, rng.uniform(-np.pi, np.pi, (40, n))])
    q[0, 1] = np.nan
    before = cal.checkpoint()
    pick = cal.suggest(q, k=10)
    assert cal.checkpoint() == before
    assert not pick.feasible[0] and pick.feasible[1:40].all()
    assert pick.reasons[0] == NOT_FINITE
    if pixel_cameras:
        truth = [_truly_visible(world, 0.0, qk) >= 3 for qk in q[40:]]
        assert np.array_equal(pick.feasible[40:], truth) and sum(truth) < 10
        assert pick.infeasible == {NOT_FINITE: 1, TOO_FEW_VISIBLE: 40 - sum(truth)}
    sigma = s.noise_px if pixel_cameras else world.setup.rig.image_sigma
    t = frames[-1].t
    for i in pick.indices:
        t += s.sample_interval
        uv = noise_free_images(world, t, q[i])
        uv = uv + sigma * rng.standard_normal(uv.shape)
        sample = oc.Sample(t, q[i], pixels=uv) if pixel_cameras else \
            oc.Sample(t, q[i], uv[0], uv[1])
        assert cal.step(sample).accepted
    reported = cal.latest().link_std
    ratio = np.array([reported[n] / v for n, v in pick.predicted_std.items()])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


# -- onlinecal plan ---------------------------------------------------------------

def test_plan_command_continues_a_log_and_its_prediction_holds(world, tmp_path, capsys):
    """``onlinecal plan`` after 20 frames (before the first fit): 30 poses
    whose predicted 1-sigma and tool RMS never grow; replayed through the
    simulator after the log's frames, the filter reports the last pose's
    predicted 1-sigma within 10%; ``--until-std`` stops at the first pose
    that reaches it; a missing setup is exit 2 with the file named."""
    import yaml

    from onlinecal.cli import main
    from onlinecal.io.logs import write_device_log
    frames = world.frames(0)[:20]
    write_device_log(tmp_path / "log", world.setup, [f.t for f in frames],
                     [f.q for f in frames], [f.z for f in frames])
    args = ["plan", str(tmp_path / "log" / "setup.toml"), "--log", str(tmp_path / "log"),
            "--candidates", "200", "--joint-range", str(SCENARIO.joint_range), "--seed", "2"]
    assert main(args + ["--frames", "30", "--out", str(tmp_path / "poses.yaml")]) == 0
    plan = yaml.safe_load((tmp_path / "poses.yaml").read_text())
    poses = plan["poses"]
    assert len(plan["joint_names"]) == 7 and len(poses) == 30
    assert [p["name"] for p in poses[:2]] == ["pose_000", "pose_001"]
    largest = [max(p["predicted_std"].values()) for p in poses]
    assert np.all(np.diff(largest) <= 0) and all(p["gain"] > 0 for p in poses)
    assert np.all(np.diff([p["predicted_tool_rms"] for p in poses]) <= 0)
    cal = _calibrator(world, frames)
    q = np.array([p["positions"] for p in poses])
    for f in _replay(world, q, 9, frames[-1].t):
        assert cal.step(f).accepted
    reported = cal.latest().link_std
    ratio = np.array([reported[n] / s for n, s in poses[-1]["predicted_std"].items()])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    target = largest[9]
    assert main(args + ["--frames", "30", "--until-std", repr(target),
                        "--out", str(tmp_path / "short.yaml")]) == 0
    short = yaml.safe_load((tmp_path / "short.yaml").read_text())["poses"]
    assert len(short) == 1 + next(j for j, v in enumerate(largest) if v <= target)
    capsys.readouterr()
    assert main(["plan", str(tmp_path / "none.toml"), "--frames", "3", "--out",
                 str(tmp_path / "p.yaml")]) == 2
    assert "none.toml: file not found" in capsys.readouterr().err


def test_gain_on_the_parameters_is_their_marginal_information():
    """With nuisance states (a camera's object pose) the gain is the log-det
    reduction of the parameters' marginal covariance, computed in
    information form; both branches of the determinant (rows fewer or more
    than states) agree; the chain rule makes greedy gains add up."""
    from onlinecal.estimators.planning import condition, greedy, information_gain
    rng = np.random.default_rng(0)
    d, links = 9, np.arange(3, 9)
    A = rng.normal(size=(d, d))
    P = A @ A.T + 0.1 * np.eye(d)
    for m in (4, 14):                          # m < d and m > d
        H = rng.normal(size=(5, m, d))
        expected = []
        for h in H:
            after = np.linalg.inv(np.linalg.inv(P) + h.T @ h)
            expected.append(0.5 * (np.linalg.slogdet(P[np.ix_(links, links)])[1]
                                   - np.linalg.slogdet(after[np.ix_(links, links)])[1]))
        np.testing.assert_allclose(information_gain(H, P, links), expected, rtol=1e-10)
        full = [0.5 * np.linalg.slogdet(np.eye(m) + h @ P @ h.T)[1] for h in H]
        np.testing.assert_allclose(information_gain(H, P), full, rtol=1e-10)
    # a semidefinite covariance (no Cholesky factor) with more rows than states
    singular = P.copy()
    singular[-1], singular[:, -1] = 0.0, 0.0
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(singular)
    direct = [0.5 * np.linalg.slogdet(np.eye(14) + h @ singular @ h.T)[1] for h in H]
    np.testing.assert_allclose(information_gain(H, singular), direct, rtol=1e-10)
    picks, gains, _, after = greedy(H, P, 3, links=links)
    total = 0.5 * (np.linalg.slogdet(P[np.ix_(links, links)])[1]
                   - np.linalg.slogdet(after[np.ix_(links, links)])[1])
    assert gains.sum() == pytest.approx(total, rel=1e-10)
    np.testing.assert_allclose(after, condition(condition(condition(P, H[picks[0]]),
                                                          H[picks[1]]), H[picks[2]]))


def test_trace_criterion_is_the_normalised_variance_reduction():
    """The "trace" criterion: each candidate's score is the weighted sum of
    the variances its measurement removes (checked against the conditioned
    covariance, zero padding rows adding nothing); greedy under it picks the
    largest and conditions the next pick on it."""
    from onlinecal.estimators.planning import condition, greedy, trace_reduction
    rng = np.random.default_rng(1)
    d = 9
    A = rng.normal(size=(d, d))
    P = A @ A.T + 0.1 * np.eye(d)
    w = np.r_[np.zeros(3), rng.uniform(0.5, 2.0, d - 3)]     # nuisance slots count nothing
    H = rng.normal(size=(6, 5, d))
    H[2, 3:] = 0.0                                         # a candidate with fewer rows
    want = [w @ (np.diag(P) - np.diag(condition(P, h))) for h in H]
    np.testing.assert_allclose(trace_reduction(H, P, w), want, rtol=1e-10)
    np.testing.assert_allclose(trace_reduction(H[2:3, :3], P, w), want[2], rtol=1e-10)
    picks, _, covariances, _ = greedy(H, P, 2, weights=w)
    assert picks[0] == int(np.argmax(want))
    second = trace_reduction(H, covariances[0], w)
    second[picks[0]] = -np.inf
    assert picks[1] == int(np.argmax(second))


def test_camera_suggests_before_the_first_fit_and_predicts_it():
    """The paper scenario, the object rotating, 8 candidates a frame: from
    the third frame the calibrator plans before its first fit (the motion
    of the buffered frames' poses, the gauge of the rank test); the
    prediction made for the frame that ends the first fit gives that fit's
    gauge and its 1-sigmas within 10%."""
    from onlinecal.estimators.planning import MIN_BUFFERED
    from onlinecal.model.config import Scenario
    from onlinecal_sim.scenario import build_world
    from onlinecal_sim.stream import stream
    world = build_world(Scenario(samples=14, seed=1, poses="active", pose_candidates=8))
    cal, picks = oc.Calibrator(world.setup), {}

    def on_pick(k, pool, pick):
        if pick is not None:
            picks[k] = (cal.motion_point() is None, dict(pick.predicted_std))

    frames = stream(world, planner=cal, on_pick=on_pick)
    while cal.motion_point() is None:            # up to the frame that ends the first fit
        next(frames)
    assert min(picks) == MIN_BUFFERED and all(before for before, _ in picks.values())
    reached = cal.latest().link_std
    predicted = picks[cal.used - 1][1]
    assert sorted(predicted) == sorted(n for n, v in reached.items() if v is not None)
    ratio = np.array([reached[n] / v for n, v in predicted.items()])
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
