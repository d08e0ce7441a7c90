"""Monte Carlo studies of the calibrators on simulated data: the shared code
of the benchmarks and of the tests' fast versions.

Every study runs on a fixed joint schedule (the scenario seed) and draws the
image noise afresh per run (``noise_seed``), so the Cramér-Rao bound of the
schedule is one number per parameter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.batch import MotionPoint, calibrate_batch, crlb
from onlinecal.config import Config
from onlinecal.dynamics import MotionLayout, motion_point

from .scenario import World, equivalent_errors
from .stream import stream

__all__ = ["Run", "Truth", "bound", "nees_band", "numerics_watch", "run_online",
           "true_motion_point"]


@dataclass(frozen=True)
class Truth:
    """The truth a calibrator can be compared with: link errors in its gauge
    (pinned parameters at 0, see ``equivalent_errors``) by name."""
    errors: dict
    pinned: tuple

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
    (1-based sample counts)."""
    cal = oc.Calibrator(world.setup, cfg)
    est, cov, std = {}, {}, {}
    frames = []
    names = None
    for k, s in enumerate(stream(world, samples=samples, noise_seed=noise_seed), start=1):
        e = cal.step(s)
        if keep_frames:
            frames.append(s)
        if k in checkpoints:
            names = tuple(n for n in world.setup.robot.parameter_names if e.identifiable[n])
            est[k] = np.array([e.link_errors[n] for n in names])
            std[k] = np.array([e.link_std[n] for n in names])
            cov[k] = cal.link_covariance(names)
    return Run(names, est, std, cov, cal.nis_sum, cal.nis_dof_sum, cal, frames)


def truth_for(world: World, pinned) -> Truth:
    e = equivalent_errors(world.setup.robot, world.true_errors, pinned)
    return Truth(dict(zip(world.setup.robot.parameter_names, e.tolist())), tuple(pinned))


def bound(world: World, frames, truth: Truth) -> dict:
    """Cramér-Rao standard deviations for these frames at the truth."""
    return crlb(world.setup, frames, true_motion_point(world), truth.vector(
        world.setup.robot.parameter_names))


def batch_reference(world: World, frames, truth: Truth):
    """The batch maximum-likelihood fit of the same frames, started at the truth."""
    return calibrate_batch(world.setup, frames, true_motion_point(world), truth.errors)


def nees_band(runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean NEES over ``runs`` runs of ``dof`` dof."""
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], runs * dof)
    return lo / runs, hi / runs


def numerics_watch(setup, frames, every: int = 1) -> dict:
    """Worst values over a run, checked every ``every`` steps: minimum
    eigenvalue of P relative to its largest, ``|P - P^T| / |P|`` (max
    norms), ``|R^T R - I|`` and ``| |q| - 1 |`` of the attitude."""
    cal = oc.Calibrator(setup)
    worst = {"min_eig": np.inf, "asymmetry": 0.0, "orthogonality": 0.0, "quaternion_norm": 0.0}
    for k, s in enumerate(frames):
        est = cal.step(s)
        f = cal._filter
        if f.P is None or k % every:
            continue
        P = f.P
        eig = np.linalg.eigvalsh(P)
        worst["min_eig"] = min(worst["min_eig"], eig[0] / eig[-1])
        worst["asymmetry"] = max(worst["asymmetry"], np.abs(P - P.T).max() / np.abs(P).max())
        worst["orthogonality"] = max(worst["orthogonality"], np.abs(f.R.T @ f.R - np.eye(3)).max())
        q = np.asarray(est.motion["orientation0"])
        worst["quaternion_norm"] = max(worst["quaternion_norm"],
                                       abs(np.linalg.norm(Rotation.from_matrix(f.R).as_quat()) - 1),
                                       abs(np.linalg.norm(q) - 1))
    return worst
