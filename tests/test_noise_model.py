"""The image-noise model (:class:`onlinecal.model.noise.NoiseModel`): one object,
built from the setup and ``[filter] measurement_scale``, that every
estimator, gate and bound takes.

Why a scale of 2 must double every reported 1-sigma, and within which
tolerance. Linearised, each estimator is the Gaussian posterior of a
linear model with measurement noise ``R = sigma^2 W`` (``W`` fixed by the
geometry), a prior ``P0`` and no process noise (the defaults):
``P^-1 = P0^-1 + J^T R^-1 J``. The estimate and ``P`` are invariant to a
common scale of ``R`` only if ``P0`` (and ``Q``) scale with it, which the
calibrator rightly does not do: ``[filter.initial_std]`` says what is known
about the arm before any image, whatever the camera noise. So with
``sigma -> 2 sigma``, per parameter (prior information ``p``, data
information ``I`` at scale 1, ``rho = p / I``)::

    std(2) / std(1) = sqrt((p + I) / (p + I / 4)) = 2 sqrt((1 + rho) / (1 + 4 rho))
                    ~ 2 (1 - 1.5 rho)

exactly 2 only when the prior is negligible, and never above 2. With
``r = std(1) / std_prior`` (so ``rho = r^2 / (1 - r^2)``), the ratio stays
>= 1.96 while ``rho <= 0.0139``, i.e. ``r <= 0.117``. At N = 200 frames of
the paper scenario ``r`` is 3e-4..6e-4 for the full estimator (ratio 2 to
5 digits) and 5e-3..6e-2 for the two-stage one, whose 1-sigmas are 10-110
times the Cramér-Rao bound (theta3: r = 0.061, rho = 0.0037, predicted
1.989; d2, which inherits stage 1's prior through the joint covariance,
measures 1.988): N = 200 keeps every parameter inside the band with a
margin of 3x in rho. Above 2 only the nonlinearity can push a ratio: the
scale-2 run is linearised at a slightly different estimate (its prior
pulls a little harder), a change of order ``rho`` times the state's 1-sigma,
far below 2 %. The Cramér-Rao bound ``(J^T R^-1 J)^-1`` has no prior, so
its ratio is 2 up to that same linearisation point (the bound is taken at
each run's own estimate). Hence the band [1.96, 2.04] for both.

The gates scale with sigma too (the per-frame pose test, the early
window's screening, the filter's innovation gates, all under the one
model): on clean data no frame is rejected at either scale, and a gross
outlier (a point 100 sigma off, a frame of garbage) is rejected at both, so
the two runs use the same frames and the ratio compares like with like.
"""

import json

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.model.config import Config, FilterConfig
from onlinecal.model.noise import NoiseModel
from onlinecal_sim import stream
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.faults import garbage, inject, outlier_point

N = 200
LOW, HIGH = 1.96, 2.04
ESTIMATORS = ("full", "two_stage")


def test_from_setup_is_the_rig_sigma_times_the_scale(paper_world):
    setup = paper_world.setup
    sigma = setup.rig.image_sigma
    assert NoiseModel.from_setup(setup).sigma == sigma
    assert NoiseModel.from_setup(setup, Config()).sigma == sigma
    assert NoiseModel.from_setup(setup, FilterConfig(measurement_scale=2.0)).sigma == 2 * sigma
    noise = NoiseModel.from_setup(setup, Config(filter=FilterConfig(measurement_scale=0.5)))
    assert noise.sigma == 0.5 * sigma and noise.variance == (0.5 * sigma) ** 2
    with pytest.raises(AttributeError):
        noise.sigma = 1.0                                   # frozen
    for bad in (0.0, -1.0, np.nan, np.inf, "x", None):
        with pytest.raises(oc.ConfigError):
            NoiseModel(bad)


def test_the_calibrator_builds_one_model_its_estimator_shares(paper_world):
    setup = paper_world.setup
    expected = NoiseModel(3.0 * setup.rig.image_sigma)
    for estimator in ESTIMATORS:
        cal = oc.Calibrator(setup, FilterConfig(estimator=estimator, measurement_scale=3.0))
        assert cal.noise == expected and cal._filter.noise is cal.noise
        if estimator == "two_stage":             # the reconstruction's sigma
            assert cal._filter.ws.noise is cal.noise and cal._filter.ws.sigma == expected.sigma


def test_reconstruction_covariance_is_the_model_s(paper_world):
    setup = paper_world.setup
    s = next(stream(paper_world, samples=1))
    base = oc.reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right)
    same = oc.reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right,
                               NoiseModel.from_setup(setup))
    wide = oc.reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right,
                               NoiseModel(2 * setup.rig.image_sigma))
    np.testing.assert_array_equal(same.cov, base.cov)
    np.testing.assert_array_equal(wide.pose, base.pose)
    np.testing.assert_allclose(wide.cov, 4 * base.cov, rtol=1e-14, atol=0)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """``onlinecal calibrate`` of one 200-frame log of the paper scenario:
    result.json per (estimator, measurement_scale)."""
    root = tmp_path_factory.mktemp("noise")
    write_simulated_log(oc.Config().scenario, root / "log", samples=N)
    out = {}
    for estimator in ESTIMATORS:
        for scale in (1, 2):
            cfg = root / f"{estimator}_{scale}.toml"
            cfg.write_text(f'[filter]\nestimator = "{estimator}"\nmeasurement_scale = {scale}\n')
            path = root / f"{estimator}_{scale}.json"
            assert main(["calibrate", str(root / "log"), "--config", str(cfg),
                         "--out", str(path)]) == 0
            out[estimator, scale] = json.loads(path.read_text())
    return out


def ratios(one: dict, two: dict, key: str) -> dict:
    """name -> result ``two``'s ``key`` over ``one``'s, for every estimated parameter."""
    return {n: two["parameters"][n][key] / p[key] for n, p in one["parameters"].items()
            if p["identifiable"]}


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_measurement_scale_2_doubles_every_std_and_crlb(results, estimator):
    """Module doc: every reported 1-sigma and every CRLB of result.json
    doubles (band [1.96, 2.04]) on the same frames, the same gauge."""
    one, two = results[estimator, 1], results[estimator, 2]
    assert one["samples"] == two["samples"]
    assert one["samples"]["used"] == N and one["samples"]["rejected"] == 0
    assert {n: p["identifiable"] for n, p in one["parameters"].items()} \
        == {n: p["identifiable"] for n, p in two["parameters"].items()}
    std, bound = ratios(one, two, "std"), ratios(one, two, "crlb")
    assert len(std) == len(bound) == 8
    assert all(LOW <= v <= HIGH for v in std.values()), std
    assert all(LOW <= v <= HIGH for v in bound.values()), bound


def test_gross_outliers_are_rejected_at_either_scale(paper_world):
    """A point 100 sigma off (5% of frames) and frame-wide garbage (2%): the
    full estimator's per-frame decisions (accepted, reason, points dropped)
    are the same at scale 1 and 2, through the early window and the
    filter's gates, and the 1-sigmas still double."""
    clean = list(stream(paper_world, samples=N, noise_seed=11))
    size = 100 * paper_world.setup.rig.image_sigma
    frames, faults, _ = inject(clean, [outlier_point(0.05, size), garbage(0.02, 0.5)], seed=11)
    assert {f.kind for f in faults} == {"outlier_point", "garbage"}
    runs = {}
    for scale in (1, 2):
        cal = oc.Calibrator(paper_world.setup, FilterConfig(measurement_scale=scale))
        ests = [cal.step(s) for s in frames]
        runs[scale] = cal, [(e.accepted, e.reason, e.points_rejected) for e in ests], ests[-1]
    (cal1, decided1, last1), (cal2, decided2, last2) = runs[1], runs[2]
    assert decided1 == decided2
    assert cal1.points_rejected > 0 and cal1.rejected["outlier_frame"] > 0
    assert cal1.rejected == cal2.rejected and cal1.points_rejected == cal2.points_rejected
    std = {n: last2.link_std[n] / v for n, v in last1.link_std.items() if v is not None}
    assert len(std) == 8 and all(LOW <= v <= HIGH for v in std.values()), std
