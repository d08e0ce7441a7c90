"""Monte Carlo studies of the calibrators on simulated data: the shared code
of the benchmarks and of the tests' fast versions.

Every study runs on a fixed joint schedule (the scenario seed) and draws the
image noise afresh per run (``noise_seed``), so the Cramér-Rao bound of the
schedule is one number per parameter.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.batch import MotionPoint, calibrate_batch, crlb
from onlinecal.config import Config, Scenario
from onlinecal.dynamics import MotionLayout, motion_point
from onlinecal.parameters import ParameterSet

from .scenario import BASE_PARAMETERS, World, build_world, equivalent_errors
from .stream import stream

__all__ = ["InitialisationTrial", "Run", "Truth", "bound", "initialisation_trial", "nees_band",
           "run_online", "true_motion_point"]


@dataclass(frozen=True)
class Truth:
    """The truth a calibrator can be compared with: link errors in its gauge
    (pinned parameters at 0, see ``equivalent_errors``) by name."""
    errors: dict
    pinned: tuple
    estimate_mount: bool = False

    def vector(self, names):
        return np.array([self.errors[n] for n in names])


def true_motion_point(world: World, t: float = 0.0) -> MotionPoint:
    """The true motion state (calibrator frame, truth.toml) at time t."""
    tm = dict(world.truth()["motion"])
    for key in ("translation_profile", "amplitude"):
        tm.pop(key, None)
    motion = oc.ObjectMotion.create(tm.pop("model"), **tm)
    layout = MotionLayout(world.setup.motion_model, world.setup.translation_degree)
    R, x = motion_point(layout, motion, t)
    return MotionPoint(t, R, x)


@dataclass
class Run:
    """One online run: per checkpoint the estimate, the filter's 1-sigma and
    covariance over the identifiable link errors (``names``), the NIS sum."""
    names: tuple
    estimates: dict
    std: dict
    cov: dict
    nis: float
    nis_dof: int
    calibrator: oc.Calibrator
    frames: list


def run_online(world: World, cfg: Config, samples: int, checkpoints, noise_seed=None,
               keep_frames: bool = False) -> Run:
    """Stream ``samples`` frames through a Calibrator and record checkpoints
    (1-based sample counts; those before the filter starts are skipped)."""
    cal = oc.Calibrator(world.setup, cfg)
    est, cov, std = {}, {}, {}
    frames = []
    names = None
    for k, s in enumerate(stream(world, samples=samples, noise_seed=noise_seed), start=1):
        e = cal.step(s)
        if keep_frames:
            frames.append(s)
        if k in checkpoints and cal.motion_point() is not None:   # not while initialising
            names = tuple(n for n in cal.params.names if e.identifiable[n])
            est[k] = np.array([e.link_errors[n] for n in names])
            std[k] = np.array([e.link_std[n] for n in names])
            cov[k] = cal.link_covariance(names)
    return Run(names, est, std, cov, cal.nis_sum, cal.nis_dof_sum, cal, frames)


def truth_for(world: World, pinned, estimate_mount: bool = False) -> Truth:
    """The truth in the gauge that pins ``pinned``: exact (``World.truth``) when
    that is the base four and the mount is known, else the closest equivalent
    arm (a fit, ``equivalent_errors``)."""
    if set(pinned) == set(BASE_PARAMETERS) and not estimate_mount:
        return Truth(dict(world.truth()["link_errors"]), tuple(pinned))
    params = ParameterSet(world.setup.robot, estimate_mount)
    e = equivalent_errors(params, world.true_robot, pinned)
    return Truth(dict(zip(params.names, e.tolist())), tuple(pinned), estimate_mount)


def bound(world: World, frames, truth: Truth) -> dict:
    """Cramér-Rao standard deviations for these frames at the truth."""
    return crlb(world.setup, frames, true_motion_point(world), truth.errors,
                estimate_mount=truth.estimate_mount)


def batch_reference(world: World, frames, truth: Truth):
    """The batch maximum-likelihood fit of the same frames, started at the truth."""
    return calibrate_batch(world.setup, frames, true_motion_point(world), truth.errors,
                           estimate_mount=truth.estimate_mount)


def nees_band(runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean NEES over ``runs`` runs of ``dof`` dof."""
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], runs * dof)
    return lo / runs, hi / runs


@dataclass(frozen=True)
class InitialisationTrial:
    """One run of :func:`initialisation_trial`."""
    rate_deg: float
    nis_per_dof: float
    band: tuple
    omega_relative_error: float
    omega_error_sigmas: float

    @property
    def passed(self) -> bool:
        """NIS consistent, and omega nowhere near -omega (whose relative error is 2)."""
        return self.band[0] <= self.nis_per_dof <= self.band[1] and self.omega_relative_error < 0.1


def initialisation_trial(seed: int, samples: int = 100) -> InitialisationTrial:
    """The paper scenario with schedule seed ``seed``, a random rotation axis
    and a rate in [2, 10] deg/s: the run's NIS per dof against its two-sided
    99% band, and the final omega error relative to |omega| and in filter
    sigmas (Mahalanobis, 3 dof)."""
    rng = np.random.default_rng(10_000 + seed)
    rate = np.radians(rng.uniform(2.0, 10.0))
    scenario = dataclasses.replace(Scenario(), seed=seed, rotation_rate=rate,
                                   rotation_axis=tuple(rng.normal(size=3)))
    world = build_world(scenario)
    cal = oc.Calibrator(world.setup, Config(scenario=scenario))
    for s in stream(world, samples=samples):
        cal.step(s)
    lo, hi = chi2.ppf([0.005, 0.995], cal.nis_dof_sum) / cal.nis_dof_sum
    layout = MotionLayout(world.setup.motion_model, world.setup.translation_degree)
    w = true_motion_point(world).x[layout.omega]
    e = cal.motion_point().x[layout.omega] - w
    P = cal.motion_covariance()[layout.omega, layout.omega]
    return InitialisationTrial(float(np.degrees(rate)), cal.nis_sum / cal.nis_dof_sum,
                               (float(lo), float(hi)), float(np.linalg.norm(e) / np.linalg.norm(w)),
                               float(np.sqrt(e @ np.linalg.solve(P, e))))
