"""Kay's two-stage calibrator (``estimator = "two_stage"``): the equations'
Jacobians, quaternion hygiene, identifiability, consistency, agreement with
the batch least squares of the same equations, and the command line. Fast
versions of ``python -m benchmarks.two_stage`` (a few seeds, bounds from
the model: chi-square quantiles)."""

import dataclasses
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from clirun import simulate_and_calibrate
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.estimators.two_stage.equations import (
    TranslationLayout,
    attitude,
    frame_of,
    gmat,
    lmat,
    qmul,
    rmat,
    rotation_equation,
    step_rotation,
    translation_equation,
)
from onlinecal.estimators.two_stage.identifiability import BASE_GAUGE
from onlinecal.model.config import FilterConfig, Scenario
from onlinecal.model.parameters import ParameterSet
from onlinecal_sim import build_world, stream
from onlinecal_sim.study import (
    mean_nees,
    monte_carlo,
    nees_band,
    nis_total,
    truth_for,
    two_stage_batch,
)

ROOT = Path(__file__).resolve().parents[1]
TWO_STAGE = FilterConfig(estimator="two_stage")
ANGLES = ("theta", "alpha")


@pytest.fixture(scope="module")
def frames(paper_world):
    return [frame_of(paper_world.setup, s) for s in stream(paper_world, samples=8)]


def fd(f, x, eps):
    """Central differences of f at x along each unit direction."""
    return np.column_stack([(f(x + eps * d) - f(x - eps * d)) / (2 * eps)
                            for d in np.eye(x.size)])


def test_quaternion_algebra_is_hamilton(rng):
    a, b = Rotation.random(2, random_state=1).as_quat()
    ab = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    assert np.allclose(qmul(a, b), ab * np.sign(ab @ qmul(a, b)))
    assert np.allclose(lmat(a) @ b, rmat(b) @ a)
    delta = 1e-7 * rng.normal(size=3)
    moved = (Rotation.from_rotvec(delta) * Rotation.from_quat(a)).as_quat()
    moved *= np.sign(moved @ a)
    assert np.allclose(moved - a, 0.5 * gmat(a) @ delta, atol=1e-13)
    assert np.allclose(gmat(a).T @ gmat(a), np.eye(3)) and np.allclose(gmat(a).T @ a, 0)


def test_step_rotation_jacobian():
    k = Rotation.from_rotvec([0.02, 0.05, 0.07]).as_quat()
    m = 3.5
    _, dK = step_rotation(k, m)

    def rotvec(x):
        K = step_rotation(x, m)[0]
        return (Rotation.from_quat(K) * Rotation.from_quat(step_rotation(k, m)[0]).inv()
                ).as_rotvec()

    assert np.allclose(fd(rotvec, k, 1e-7), dK, atol=1e-7)


def test_eq33_jacobian_matches_finite_differences(paper_world, frames):
    """Eq. (33) at an arbitrary state: dh/dk (tangent), dh/d(theta, alpha)
    through both attitudes, dh/dn_prev, dh/dn_new."""
    setup = paper_world.setup
    n = setup.robot.n
    cols = np.arange(2 * n)
    e0 = np.r_[np.full(2 * n, 0.01), np.zeros(2 * n)]
    k = Rotation.from_rotvec([0.03, 0.05, 0.07]).as_quat()
    zero = np.zeros(3)

    def h_of(k=k, u=e0[:2 * n], n_prev=zero, n_new=zero):
        e = np.r_[u, np.zeros(2 * n)]
        return rotation_equation(k / np.linalg.norm(k), 1, attitude(setup, frames[2], e),
                                 attitude(setup, frames[3], e), n_prev, n_new, cols)

    _, Hk, Hu, Hp, Hn, _ = h_of()
    assert np.allclose(fd(lambda x: h_of(k=x)[0], k, 1e-7) @ gmat(k), Hk @ gmat(k), atol=1e-7)
    assert np.allclose(fd(lambda x: h_of(u=x)[0], e0[:2 * n], 1e-7), Hu, atol=1e-6)
    assert np.allclose(fd(lambda x: h_of(n_prev=x)[0], zero, 1e-7), Hp, atol=1e-7)
    assert np.allclose(fd(lambda x: h_of(n_new=x)[0], zero, 1e-7), Hn, atol=1e-7)
    # not trivially satisfied: both Jacobians exceed the comparisons' atol 1000-fold
    assert np.abs(Hu).max() > 1e-3 and np.abs(Hk @ gmat(k)).max() > 1e-3


def test_eq38_jacobian_matches_finite_differences(paper_world, frames, rng):
    """Eq. (38): exactly linear in the stage-2 state; dh/d(k, theta, alpha) for
    the stage-1 errors, the a/d correction moving with the axes included."""
    from onlinecal.estimators.two_stage.translation_stage import axis_basis
    setup = paper_world.setup
    n, m = setup.robot.n, setup.translation_degree
    cols = np.arange(2 * n)
    k = Rotation.from_rotvec(0.087 * np.array([1, 2, 3]) / np.sqrt(14)).as_quat()
    E = axis_basis(k)
    s2 = rng.normal(0, 5, 2 * n + 2 + 3 * m + 3)
    u0 = np.full(2 * n, 0.01)

    def h_of(u=u0, k=k, s=s2):
        e = np.r_[u, np.zeros(2 * n)]
        return translation_equation(setup, frames[6], frames[0], attitude(setup, frames[6], e),
                                    attitude(setup, frames[0], e), k / np.linalg.norm(k),
                                    TranslationLayout(E, cols), s)

    h, H, R, Hs1 = h_of()
    assert np.allclose(fd(lambda x: h_of(s=x)[0], s2, 1e-3), H, atol=1e-9)
    assert np.allclose(h_of(s=s2 + 1.0)[0], h + H.sum(axis=1), atol=1e-9)      # linear
    assert np.allclose(fd(lambda x: h_of(u=x)[0], u0, 1e-7), Hs1[:, 4:], rtol=1e-6, atol=1e-4)
    assert np.allclose(fd(lambda x: h_of(k=x)[0], k, 1e-7) @ gmat(k), Hs1[:, :4] @ gmat(k),
                       rtol=1e-6, atol=1e-3)
    assert np.all(np.linalg.eigvalsh(R) > 0)


def test_eq33_and_eq38_vanish_at_the_truth(paper_world):
    """Noise-free data through the true link errors satisfy both equations
    (the exactness docs/model.md sections 6 and 7 claim), at the truth's k."""
    from onlinecal.estimators.two_stage.translation_stage import axis_basis
    setup = paper_world.setup
    n = setup.robot.n
    clean = [frame_of(setup, s) for s in stream(paper_world, samples=5, noise=False)]
    truth = truth_for(paper_world, ("theta1", "alpha0", "a0", "d1"))
    e = truth.vector(setup.robot.parameter_names)
    tm = paper_world.truth()["motion"]
    k = Rotation.from_rotvec(np.asarray(tm["omega"]) * setup.sample_interval).as_quat()
    zero = np.zeros(3)
    att = [attitude(setup, f, e) for f in clean]
    for a, b in pairwise(att):
        h = rotation_equation(k, 1, a, b, zero, zero, np.arange(2 * n))[0]
        assert np.abs(h).max() < 1e-12
    E = axis_basis(k)
    e_ang = np.r_[e[:2 * n], np.zeros(2 * n)]
    centre = np.asarray(tm["centre0"])
    s2 = np.r_[e[2 * n:], E.T @ centre, np.ravel(tm["translation"]), zero]
    for f in clean[1:]:
        h = translation_equation(setup, f, clean[0], attitude(setup, f, e_ang),
                                 attitude(setup, clean[0], e_ang), k,
                                 TranslationLayout(E, np.arange(2 * n)), s2)[0]
        # the centre's component along the axis is the gauge E removes
        assert np.abs(h).max() < 1e-8 * (1 + abs(np.dot(centre, k[:3])))


def test_stages_and_quaternion_hygiene(paper_world):
    """Stage names per sample (stage 1 takes its buffered frames over the
    steps from sample 10, and stage 2 runs once the switch's work, spread
    over the steps from sample 50, has ended: ``deferred`` set meanwhile,
    and only then); k unit
    norm with w > 0 and sign-continuous, its covariance tangent; every
    innovation O(noise), never the O(1) of a sign flip (each step's NIS,
    over the frames it updated, below its chi2 1e-6 quantile)."""
    cal = oc.Calibrator(paper_world.setup, TWO_STAGE)
    stages, ks, nis, deferred = [], [], [], []
    for s in stream(paper_world, samples=80):
        est = cal.step(s)
        stages.append(est.stage)
        deferred.append(est.deferred)
        f = cal._filter
        if f.rotation is not None:
            ks.append(f.rotation.k.copy())
            P = f.rotation.P
            assert np.abs(P[:4, :4] @ ks[-1]).max() < 1e-12 * np.abs(P[:4, :4]).max()
        if est.nis is not None:
            nis.append(est.nis / chi2.ppf(1 - 1e-6, est.nis_dof))
    start = stages.index("translation")
    assert stages[:9] == ["initialising"] * 9 and 49 < start < 80
    assert stages[9:start] == ["rotation"] * (start - 9) and set(stages[start:]) == {"translation"}
    caught = deferred.index(False, 9)
    assert not any(deferred[:9]) and 9 < caught < 15 and all(deferred[9:caught])
    assert deferred[49:start] == [True] * (start - 49) and not any(deferred[caught:49])
    assert not deferred[-1]
    ks = np.array(ks)
    assert np.allclose(np.linalg.norm(ks, axis=1), 1, atol=1e-12) and np.all(ks[:, 3] > 0)
    assert np.all(np.sum(ks[1:] * ks[:-1], axis=1) > 0.999)
    assert max(nis) < 1
    assert cal.state_dim == (4 + 4 + 6) + (4 + 2 + 3 + 3)


@pytest.mark.parametrize("demo", ["paper", "puma560", "panda"])
def test_identifiability_is_found_per_stage(demo):
    """Base four for every arm (a0 and d1 pinned before stage 2's test,
    which pins them too); the PUMA's parallel pair: theta3 has the
    orientation column of theta2, so stage 1 carries it (reported
    identifiable, at its prior along the pair's split) and stage 2's test,
    which tells the split from the centroid, keeps it; d3 is pinned in
    stage 2 (before it, the a/d errors are reported at their prior, not
    estimated yet; its rank test spread over the steps after the switch:
    stage 2 runs by 30 samples later)."""
    from onlinecal.io.result import RunSummary, result_dict
    cfg = oc.load_config(ROOT / "demos" / f"{demo}.toml")
    world = build_world(cfg.scenario)
    cal = oc.Calibrator(world.setup, dataclasses.replace(cfg.filter, estimator="two_stage"))
    for k, s in enumerate(stream(world, samples=cfg.filter.stage_switch + 30), start=1):
        est = cal.step(s)
        if k == cfg.filter.identification_frames(world.setup.motion_model):
            pinned = {n for n, ok in est.identifiable.items() if not ok}
            assert pinned == set(BASE_GAUGE)
            assert cal._filter._carried == (("theta3",) if demo == "puma560" else ())
            assert set(cal._filter._ident1.pinned) == {"theta1", "alpha0"} | set(
                cal._filter._carried)
            # a/d but the base gauge's: identifiable, not estimated yet, at their prior
            ad = [n for n in world.setup.robot.parameter_names
                  if not n.startswith(ANGLES) and n not in BASE_GAUGE]
            assert list(est.not_estimated) == ad
            params = ParameterSet(world.setup.robot)
            prior = dict(zip(params.names, params.prior_std(cfg.filter)))
            for n in ad:
                assert est.link_errors[n] == 0.0 and est.link_std[n] == prior[n]
            run = RunSummary(used=k, rejected={}, points_rejected=0, nis_sum=0.0,
                             nis_dof_sum=0, frame_dof=6)
            entry = result_dict(est, run, estimator="two_stage")
            assert entry["parameters"][ad[0]] == {"error": 0.0, "std": est.link_std[ad[0]],
                                                  "identifiable": True, "estimated": False}
    assert est.not_estimated == ()
    assert est.stage == "translation"
    pinned = {n for n, ok in est.identifiable.items() if not ok}
    extra = {"d3"} if demo == "puma560" else set()
    assert pinned == {"theta1", "alpha0", "a0", "d1"} | extra
    ratio = cal._filter.identifiability.ratio
    assert max(ratio[n] for n in pinned) < 1e-6
    assert min(ratio[n] for n in ratio if n not in pinned) > 1e-3
    for n in pinned:
        assert est.link_errors[n] == 0.0 and est.link_std[n] is None


def test_the_base_gauge_is_pinned_from_the_first_frame(paper_world):
    """The base four are reported pinned (identifiable False, error 0, no
    1-sigma) in every Estimate, from the first frame to the 30th (stage 1
    running, stage 2 not yet: a0 and d1 pinned before its test), and in
    result.json at 30 frames."""
    from onlinecal.io.result import RunSummary, result_dict
    cal = oc.Calibrator(paper_world.setup, TWO_STAGE)
    for k, s in enumerate(stream(paper_world, samples=30), start=1):
        est = cal.step(s)
        assert {n for n, ok in est.identifiable.items() if not ok} == set(BASE_GAUGE), k
        assert not set(BASE_GAUGE) & set(est.not_estimated)
    assert est.stage == "rotation" and "a1" in est.not_estimated
    run = RunSummary(used=30, rejected={}, points_rejected=0, nis_sum=0.0, nis_dof_sum=0,
                     frame_dof=6)
    result = result_dict(est, run, estimator="two_stage")
    for n in BASE_GAUGE:
        assert result["parameters"][n]["identifiable"] is False, n
        assert est.link_errors[n] == 0.0 and est.link_std[n] is None, n
    assert result["parameters"]["a1"]["identifiable"] is True


@pytest.fixture(scope="module")
def default_runs():
    return monte_carlo(8, 100, (70, 100), TWO_STAGE, keep=True)


def test_nees_and_nis_are_inside_their_chi2_bands(default_runs):
    """Mean NEES over 8 runs of 8 dof (both stages, cross-covariance
    included) inside the two-sided 99% chi2(64)/8 band at 0.5 px (at N = 70,
    soon after stage 2 has begun: its start is spread over the steps after
    the switch, and at 100), and the NIS
    summed over every update inside its 99% band: the augmented MA(1) noise
    of stage 1 and the joint covariance of stage 2 make the reported
    1-sigma honest."""
    _, out, names, truth = default_runs
    band = nees_band(len(out), len(names), 0.99)
    nees = {N: mean_nees(out, N, truth) for N in (70, 100)}
    assert all(band[0] <= v <= band[1] for v in nees.values()), (nees, band)
    total, dof = nis_total(out)
    assert chi2.ppf(0.005, dof) <= total <= chi2.ppf(0.995, dof), total / dof


def test_online_equals_batch(default_runs):
    """At N = 100 the online estimate is within 0.1 of its 1-sigma of the
    batch fit of the same equations with the filter's priors: the
    maximum-likelihood fit of the attitudes eq. (33) differences (its MA(1)
    GLS) and the least squares of eq. (38), jointly, each frame's centroid
    given its rotation error from the switch on (solve_joint). What is
    left is the filter's one linearisation per update (0.02 here)."""
    _, out, _, _ = default_runs
    for r in out[:2]:
        diff = r.estimates[100] - two_stage_batch(r, 100)
        assert np.all(np.abs(diff) < 0.1 * r.std[100]), diff / r.std[100]


def test_low_noise_meets_the_papers_convergence():
    """At 0.005 px (sigma 1e-5) the paper's Figs. 3 and 5: theta/alpha RMS
    below 0.05 deg (10% of the initial error) by sample 30, a/d below 0.5
    (10%) by sample 150, over 3 runs."""
    world = build_world(dataclasses.replace(Scenario(), noise_px=0.005))
    names = world.setup.robot.parameter_names
    truth = truth_for(world, ("theta1", "alpha0", "a0", "d1"))
    angles = [n for n in names if n.startswith(ANGLES) and n not in truth.pinned]
    lengths = [n for n in names if not n.startswith(ANGLES) and n not in truth.pinned]
    err = {30: [], 150: []}
    for seed in range(3):
        cal = oc.Calibrator(world.setup, TWO_STAGE)
        for k, s in enumerate(stream(world, samples=150, noise_seed=seed), start=1):
            est = cal.step(s)
            if k in err:
                group = angles if k == 30 else lengths
                err[k] += [est.link_errors[n] - truth.errors[n] for n in group]
    assert np.degrees(np.sqrt(np.mean(np.square(err[30])))) < 0.05
    assert np.sqrt(np.mean(np.square(err[150]))) < 0.5


def test_precession_is_refused():
    world = build_world(dataclasses.replace(Scenario(), motion_model="constant_precession",
                                            body_rate=0.05))
    with pytest.raises(oc.ConfigError, match="constant_precession"):
        oc.Calibrator(world.setup, TWO_STAGE)


def test_cli_calibrate_two_stage_end_to_end(tmp_path):
    """simulate -> calibrate (two_stage) -> result.json agrees with truth.toml
    within 4.4 reported sigma (two-sided 1e-5 per parameter); the history
    has one row per frame with the stage of each (stage 2 from the end of
    the switch's spread work on)."""
    (tmp_path / "ts.toml").write_text('[filter]\nestimator = "two_stage"\n')
    result, truth = simulate_and_calibrate(tmp_path, 80, "--config", "ts.toml", "--history",
                                           "h.csv")
    for name, p in result["parameters"].items():
        if p["identifiable"]:
            assert abs(p["error"] - truth["link_errors"][name]) < 4.4 * p["std"], name
            assert p["std"] >= p["crlb"]            # never better than the full information
    assert result["estimator"] == "two_stage" and result["samples"]["used"] == 80
    assert set(result["motion"]) >= {"omega", "orientation0", "centre0", "translation"}
    assert np.linalg.norm(np.subtract(result["motion"]["omega"], truth["motion"]["omega"])) < 1e-3
    rows = (tmp_path / "h.csv").read_text().splitlines()
    assert len(rows) == 81
    stages = [row.split(",")[4] for row in rows[1:]]
    assert stages[9] == stages[49] == "rotation" and stages[-1] == "translation"


def test_a_carried_error_stage_2_leaves_undetermined_is_pinned(monkeypatch):
    """Where stage 2's rank test leaves a carried error undetermined (forced
    here for the PUMA's theta3, which eq. (38) does determine), the switch
    conditions stage 1's state on it being zero and drops its column: it
    is then reported pinned (error 0, no 1-sigma), and a checkpoint taken
    during the replay that follows continues bit-identically."""
    from onlinecal.estimators.identifiability import Identifiability
    from onlinecal.estimators.two_stage import switch as two_stage
    from onlinecal.estimators.two_stage.joint import condition_on_zero
    test = two_stage.translation_rank

    def blind(*args, **kwargs):
        ident = test(*args, **kwargs)
        assert ident.identifiable["theta3"]
        return Identifiability({**ident.identifiable, "theta3": False}, ident.ratio,
                               ident.motion_null, ident.threshold)

    monkeypatch.setattr(two_stage, "translation_rank", blind)
    cfg = oc.load_config(ROOT / "demos" / "puma560.toml")
    world = build_world(cfg.scenario)
    fc = dataclasses.replace(cfg.filter, estimator="two_stage")
    samples = list(stream(world, samples=90))
    cal = oc.Calibrator(world.setup, fc)
    f, seen = cal._filter, {}
    pin = f._pin

    def spy(slots):
        seen["in"] = (f.rotation.x, f.rotation.P, list(slots))
        pin(slots)
        seen["out"] = (f.rotation.x, f.rotation.P)

    f._pin = spy
    names = world.setup.robot.parameter_names
    theta3 = names.index("theta3")
    blob = None
    for k, s in enumerate(samples, start=1):
        cal.step(s)
        if k == cfg.filter.identification_frames(world.setup.motion_model):
            assert f._carried == ("theta3",) and theta3 in f.rotation.cols
            slot = f.rotation.u.start + list(f.rotation.cols).index(theta3)
        if blob is None and f._switch is not None and f._switch.phase == "replay":
            blob, rest = cal.checkpoint(), samples[k:]
            x, P, slots = seen["in"]
            assert slots == [slot]
            keep = np.setdiff1d(np.arange(x.size), slots)
            xc, Pc = condition_on_zero(x, P, slots)
            xc[:4] /= np.linalg.norm(xc[:4])
            assert np.array_equal(seen["out"][0], xc[keep])
            assert np.array_equal(seen["out"][1], Pc[np.ix_(keep, keep)])
            assert theta3 not in f.rotation.cols
    assert blob is not None and f.stage == "translation"
    est = cal.latest()
    assert not est.identifiable["theta3"] and est.link_errors["theta3"] == 0.0
    assert est.link_std["theta3"] is None
    restored = oc.Calibrator.restore(blob)
    for s in rest:
        restored.step(s)
    assert np.array_equal(restored._filter.x, f.x) and np.array_equal(restored._filter.P, f.P)
