"""The full-information calibrator: consistency, efficiency against the
Cramér-Rao bound, agreement with the batch maximum-likelihood fit. Fast
versions of benchmarks/efficiency.py (a few seeds, bounds from the model)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.model.config import Scenario
from onlinecal_sim import build_world
from onlinecal_sim.study import (
    batch_reference,
    bound,
    initialisation_trial,
    mean_nees,
    monte_carlo,
    nees_band,
    nis_total,
    run_online,
    truth_for,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper_runs():
    return monte_carlo(8, 100, (15, 30, 50, 100), keep=True)


def test_nees_is_inside_the_chi2_band(paper_runs):
    """Mean NEES over 8 runs of 8 dof inside the two-sided 99% chi2(64)/8 band."""
    _, out, names, truth = paper_runs
    lo, hi = nees_band(len(out), len(names), 0.99)
    for N in (50, 100):
        assert lo <= mean_nees(out, N, truth) <= hi, (N, mean_nees(out, N, truth), lo, hi)


def test_nis_is_inside_the_chi2_band(paper_runs):
    total, dof = nis_total(paper_runs[1])
    lo, hi = chi2.ppf([0.005, 0.995], dof)
    assert lo <= total <= hi, (total / dof)


def test_reported_std_is_the_cramer_rao_bound(paper_runs):
    """At N = 100 the filter's 1-sigma equals the bound of the same frames
    (to 5%): it extracts all the information there is."""
    world, out, names, truth = paper_runs
    b = bound(world, out[0].frames[:100], truth)
    ratio = out[0].std[100] / np.array([b[n] for n in names])
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_rms_error_is_near_the_bound(paper_runs):
    """RMS/CRLB over 8 runs: a chi(8)/sqrt(8) variable per parameter; its 99.9%
    quantile is 1.82, so an efficient estimator stays below it."""
    world, out, names, truth = paper_runs
    b = bound(world, out[0].frames[:100], truth)
    err = np.array([r.estimates[100] for r in out]) - truth.vector(names)
    ratio = np.sqrt(np.mean(err ** 2, axis=0)) / np.array([b[n] for n in names])
    assert ratio.max() < np.sqrt(chi2.ppf(0.999, 8) / 8), ratio


def test_online_equals_batch(paper_runs):
    """The online estimate at N = 100 is within 0.5 bound of the batch ML fit
    of the same frames (the benchmark reports the median, ~0.1)."""
    world, out, names, truth = paper_runs
    b = bound(world, out[0].frames[:100], truth)
    for r in out[:3]:
        fit = batch_reference(world, r.frames[:100], truth)
        diff = np.abs(r.estimates[100] - np.array([fit.errors[n] for n in names]))
        assert np.all(diff / np.array([b[n] for n in names]) < 0.5)


def test_faster_convergence_than_the_paper(paper_runs):
    """Paper Figs. 3 and 5 need ~30 samples for theta/alpha to 0.05 deg and
    50-150 for a/d to 0.5; the full-information filter is there by 15 and 30."""
    _, out, names, truth = paper_runs
    tv = truth.vector(names)
    ang = np.array([n.startswith(("theta", "alpha")) for n in names])
    e15 = np.array([r.estimates[15] - tv for r in out])
    e30 = np.array([r.estimates[30] - tv for r in out])
    assert np.degrees(np.sqrt(np.mean(e15[:, ang] ** 2))) < 0.05
    assert np.sqrt(np.mean(e30[:, ~ang] ** 2)) < 0.5


@pytest.mark.parametrize("changes", [dict(motion_model="static"),
                                     dict(motion_model="constant_precession", body_rate=0.05)],
                         ids=["static", "precession"])
def test_other_motion_models_are_consistent(changes):
    """Static and precession: mean NEES over 4 runs at N = 80 inside the 99%
    band, and the NIS of every run inside its own two-sided 99% band (a
    precession started from too short a window drifts off: NIS/dof 1.1-2.8)."""
    _, out, names, truth = monte_carlo(4, 80, (80,), **changes)
    for r in out:
        lo, hi = chi2.ppf([0.005, 0.995], r.nis_dof)
        assert lo <= r.nis <= hi, r.nis / r.nis_dof
    tv = truth.vector(names)
    nees = [(r.estimates[80] - tv) @ np.linalg.solve(r.cov[80], r.estimates[80] - tv)
            for r in out]
    lo, hi = nees_band(len(out), len(names), 0.99)
    assert lo <= np.mean(nees) <= hi, np.mean(nees)


def test_motion_estimate_is_consistent(paper_runs):
    """The motion state now (attitude, position, omega, b1; not the lever,
    whose component along the axis is a gauge) against the truth, in the
    filter's own covariance: chi2(12) below its 99.9% quantile in every run,
    and the reported orientation0/centre0 match truth.toml. orientation0 is
    ``Exp(-omega t) R(t)``: to first order its error (left, base frame) is
    ``Exp(-omega t) (d_att - Jl(omega t) t d_omega)``, whose covariance
    follows from the filter's; chi2(3) below its 99.9% quantile."""
    from scipy.spatial.transform import Rotation

    from onlinecal.numerics.rotations import left_jacobian
    from onlinecal_sim.study import true_motion_point
    world, out, _, _ = paper_runs
    for r in out:
        f = r.calibrator._filter
        L, p = f.layout, r.calibrator.motion_point()
        ref = true_motion_point(world, p.t)
        e = p.x - ref.x
        e[:3] = Rotation.from_matrix(p.R @ ref.R.T).as_rotvec()
        idx = np.r_[0:9, L.b(1)]
        assert e[idx] @ np.linalg.solve(f.P[np.ix_(idx, idx)], e[idx]) < chi2.ppf(0.999, 12)
    r = out[0]
    f, p = r.calibrator._filter, r.calibrator.motion_point()
    est, tm = r.calibrator.latest(), world.truth()["motion"]
    omega_t = p.x[f.layout.omega] * p.t
    G = np.zeros((3, f.P.shape[0]))
    G[:, 0:3] = np.eye(3)
    G[:, f.layout.omega] = -left_jacobian(omega_t) * p.t
    G = Rotation.from_rotvec(-omega_t).as_matrix() @ G
    e0 = (Rotation.from_quat(est.motion["orientation0"])
          * Rotation.from_quat(tm["orientation0"]).inv()).as_rotvec()
    assert e0 @ np.linalg.solve(G @ f.P @ G.T, e0) < chi2.ppf(0.999, 3)
    assert np.linalg.norm(np.subtract(est.motion["centre0"], tm["centre0"])) < 1.0


def test_estimate_reports_stage_and_frames():
    """The first fit starts once ``START_SHARE`` of the 10 identification
    frames are buffered and is spread over the next steps (``deferred``
    meanwhile); the filter runs from the step it ends, by the 15th frame."""
    from onlinecal.estimators.full.schedule import MIN_START, START_SHARE
    world = build_world(Scenario())
    cal = oc.Calibrator(world.setup)
    from onlinecal_sim import stream
    ests = [cal.step(s) for s in stream(world, samples=20)]
    stages = [e.stage for e in ests]
    start, begin = stages.index("full"), max(MIN_START, int(START_SHARE * 10)) - 1
    assert stages[:start] == ["initialising"] * start and 9 < start < 15
    assert [e.deferred for e in ests[:start]] == [False] * begin + [True] * (start - begin)
    assert not ests[start].deferred and set(stages[start:]) == {"full"}
    assert cal.state_dim == 15 + 8 and cal.meas_dim == 16


def test_unknown_mount_pins_what_it_absorbs_and_stays_consistent():
    """Hand-eye unknown (true mount error 1 deg / 2 units, demos/handeye.toml):
    the rank test pins theta3 and d3 beside the base four (docs/model.md section
    8), and the mean NEES of the 12 estimated parameters (6 links, 6 mount)
    over 4 runs at N = 100 is inside the two-sided 99% chi-square band."""
    cfg = oc.load_config(ROOT / "demos" / "handeye.toml")
    world = build_world(cfg.scenario)
    out = [run_online(world, cfg, 100, (100,), noise_seed=k) for k in range(4)]
    names = out[0].names
    pinned = [n for n in out[0].calibrator.params.names if n not in names]
    assert sorted(pinned) == sorted(["theta1", "alpha0", "a0", "d1", "theta3", "d3"])
    assert {f"mount_{c}" for c in ("rx", "ry", "rz", "x", "y", "z")} <= set(names)
    truth = truth_for(world, pinned, estimate_mount=True)
    tv = truth.vector(names)
    nees = [(r.estimates[100] - tv) @ np.linalg.solve(r.cov[100], r.estimates[100] - tv)
            for r in out]
    lo, hi = nees_band(len(out), len(names), 0.99)
    assert lo <= np.mean(nees) <= hi, np.mean(nees)
    corrected = out[0].calibrator.corrected_robot()
    assert not np.allclose(corrected.mount, world.setup.robot.mount)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_omega_initialisation_never_takes_the_sign_minimum(seed):
    """No omega guess from the user: random axis and rate per seed; the
    run's NIS stays in its two-sided 99% band and omega ends within 10% of
    the truth (-omega would be 200% off). 50 seeds: benchmarks.initialisation."""
    trial = initialisation_trial(seed, samples=60)
    assert trial.passed, trial


def test_efficient_ratio_spread_matches_the_chi_square_law():
    """One parameter: RMS / sigma over R runs of an efficient estimator is
    sqrt(chi2(R) / R); the simulated spread has that law (quantiles within
    0.01, about five standard errors of a quantile of 20,000 draws), and
    correlation changes nothing for a single ratio."""
    from onlinecal_sim.study import efficient_ratios
    runs = 50
    cov = np.array([[4.0, 1.9], [1.9, 1.0]])                # correlation 0.95
    r = efficient_ratios(cov, runs, draws=20000, seed=1)
    for q in (0.05, 0.5, 0.95):
        expected = np.sqrt(chi2.ppf(q, runs) / runs)
        assert abs(np.quantile(r[:, 0], q) - expected) < 0.01
        assert abs(np.quantile(r[:, 1], q) - expected) < 0.01
    # strongly correlated parameters move together: their ratios correlate
    assert np.corrcoef(r[:, 0], r[:, 1])[0, 1] > 0.8
