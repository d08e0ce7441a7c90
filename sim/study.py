"""Monte Carlo studies of the calibrators on simulated data: the shared code
of the benchmarks and of the tests' fast versions.

Every study runs on a fixed joint schedule (the scenario seed) and draws the
image noise afresh per run (``noise_seed``), so the Cramér-Rao bound of the
schedule is one number per parameter.

The runs of a study are independent tasks, each seeded by its own run
number: an :class:`Executor` runs them in this process, on local worker
processes or on Ray (``--workers`` / ``--ray``, :func:`add_executor_arguments`),
and the numbers are the same in each case.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.cli import positive_int
from onlinecal.estimators.batch import BatchProblem, GaugeOptions, calibrate_batch, crlb, fit
from onlinecal.estimators.frame_check import check_frame
from onlinecal.estimators.full.priors import fit_priors
from onlinecal.io.parallel import run_tasks
from onlinecal.model.config import Config, FilterConfig, Scenario
from onlinecal.model.dynamics import MotionLayout, MotionPoint, motion_point
from onlinecal.model.parameters import TIME_OFFSET, ParameterSet

from .scenario import BASE_PARAMETERS, World, build_world, equivalent_errors
from .stream import stream

__all__ = ["SERIAL", "Executor", "InitialisationTrial", "Run", "Truth", "add_executor_arguments",
           "bound", "efficient_ratios", "filter_posterior", "initialisation_trial", "mean_nees",
           "monte_carlo", "nees_band", "nis_total", "numerics_watch", "online_runs", "run_online",
           "true_motion_point", "two_stage_batch"]


@dataclass(frozen=True)
class Executor:
    """Where a study's runs go: ``workers`` local processes (1: this
    process), or a Ray cluster (``ray``: ``""`` a local one, else its
    address; :func:`onlinecal.io.parallel.run_tasks`)."""
    workers: int | None = 1
    ray: str | None = None

    def map(self, function, items) -> list:
        """``[function(x) for x in items]``, in order."""
        return run_tasks(function, items, self.workers, self.ray)

    @classmethod
    def from_args(cls, args) -> Executor:
        """The executor of :func:`add_executor_arguments`' options."""
        return cls(args.workers or (None if args.ray is not None else 1), args.ray)


SERIAL = Executor()


def add_executor_arguments(parser) -> None:
    """A study's ``--workers N`` and ``--ray [ADDRESS]``."""
    parser.add_argument("--workers", type=positive_int, metavar="N",
                        help="runs on N local worker processes (default: in this process); "
                             "with --ray and no address, the local cluster's CPUs. The "
                             "numbers are the serial ones: each run has its own seed")
    parser.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                        help="runs as Ray tasks: on a local cluster, or the one at ADDRESS")


@dataclass(frozen=True)
class Truth:
    """The truth a calibrator can be compared with: link errors in its gauge
    (pinned parameters at 0, see ``equivalent_errors``) by name."""
    errors: dict
    pinned: tuple
    estimate_mount: bool = False

    def vector(self, names):
        return np.array([self.errors[n] for n in names])


def truth_change(world: World, truth: Truth, t: float) -> dict:
    """How far each parameter ``truth`` does not pin has moved by time ``t``
    on a changing arm (``[scenario.drift]``, ``[[scenario.knock]]``): name ->
    the change of its true value since time 0. In ``truth``'s gauge exactly
    for the base four's and for parameters the gauge does not mix with
    pinned ones; otherwise to first order (a refit of ``equivalent_errors``
    per frame would take a second each)."""
    start, now = world.truth_errors([0.0, t])
    change = now - start
    return {name: dv for name, dv in zip(world.truth_names, change.tolist())
            if name in truth.errors and name not in truth.pinned}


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
    covariance over the link errors identifiable then (``names_at``;
    ``names`` those of the last checkpoint), the motion estimate, the NIS sum."""
    names: tuple
    estimates: dict
    std: dict
    cov: dict
    nis: float
    nis_dof: int
    calibrator: oc.Calibrator
    frames: list
    names_at: dict
    motion: dict


def run_online(world: World, cfg: Config, samples: int, checkpoints, noise_seed=None,
               keep_frames: bool = False, frames=None) -> Run:
    """Stream ``samples`` frames (or the given ``frames``) through a
    Calibrator and record checkpoints (1-based sample counts; those before
    the filter starts are skipped)."""
    cal = oc.Calibrator(world.setup, cfg)
    est, cov, std, names_at, motion = {}, {}, {}, {}, {}
    source = stream(world, samples=samples, noise_seed=noise_seed) if frames is None else frames
    kept = []
    names = None
    for k, s in enumerate(source, start=1):
        e = cal.step(s)
        if keep_frames:
            kept.append(s)
        if k in checkpoints and cal.motion_point() is not None:   # not while initialising
            names = tuple(n for n in cal.params.names if e.identifiable[n])
            est[k] = np.array([e.link_errors[n] for n in names])
            std[k] = np.array([e.link_std[n] for n in names])
            cov[k] = cal.link_covariance(names)
            names_at[k], motion[k] = names, e.motion
    return Run(names, est, std, cov, cal.nis_sum, cal.nis_dof_sum, cal, kept, names_at,
               motion)


def _online_task(world: World, cfg: Config, samples: int, checkpoints, task) -> Run:
    seed, keep = task
    return run_online(world, cfg, samples, checkpoints, noise_seed=seed, keep_frames=keep)


def online_runs(world: World, cfg: Config, samples: int, checkpoints, seeds, keep=False,
                executor: Executor = SERIAL) -> list[Run]:
    """:func:`run_online` for each noise seed of ``seeds``, frames kept for
    the first (all with ``keep``), on ``executor``."""
    tasks = [(seed, keep or k == 0) for k, seed in enumerate(seeds)]
    return executor.map(partial(_online_task, world, cfg, samples, checkpoints), tasks)


def monte_carlo(runs: int, samples: int, checkpoints, filter_cfg=None, keep=False,
                world: World | None = None, executor: Executor = SERIAL, **changes):
    """``runs`` online runs (noise seeds 0..runs-1) on the default scenario
    with ``changes`` (or on ``world``), frames kept for run 0 (all with
    ``keep``), on ``executor``. Returns ``(world, runs, names, truth)``: the
    identifiable names at the last checkpoint and the truth in that gauge."""
    if world is None:
        world = build_world(dataclasses.replace(Scenario(), **changes))
    cfg = Config(scenario=world.scenario, filter=filter_cfg or FilterConfig())
    out = online_runs(world, cfg, samples, checkpoints, range(runs), keep, executor)
    names = out[0].names
    params = out[0].calibrator.params
    truth = truth_for(world, [n for n in params.names if n not in names], params.mount)
    return world, out, names, truth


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
    return crlb(BatchProblem(world.setup, frames), true_motion_point(world), truth.errors,
                GaugeOptions(estimate_mount=truth.estimate_mount))


def batch_reference(world: World, frames, truth: Truth):
    """The batch maximum-likelihood fit of the same frames, started at the truth."""
    return calibrate_batch(BatchProblem(world.setup, frames), true_motion_point(world),
                           truth.errors, GaugeOptions(estimate_mount=truth.estimate_mount))


def filter_posterior(cal, frames):
    """The batch posterior of ``frames`` under the full estimator's own
    model: the MAP fit (:func:`onlinecal.estimators.batch.fit`) with the
    calibrator's noise model now, the priors of its window fits
    (:func:`onlinecal.estimators.full.priors.fit_priors`) and its gauge (the parameters
    in its state, the time offset included), started at its estimate now,
    each frame's outlier points dropped by its pose test first (as
    ``onlinecal calibrate --batch`` does). Returns ``(names, errors, cov,
    dropped)``: the identifiable link errors' names, MAP values and
    covariance, and the frames and points the pose test dropped."""
    f, est = cal.filter, cal.latest()
    setup, L, noise = cal.setup, f.layout, cal.noise
    values = dict(est.link_errors)
    if f.params.time_offset:
        values[TIME_OFFSET] = est.time_offset["value"] or 0.0
    e0 = f.params.vector(values)
    ref = cal.motion_point()
    cols, prior, centre = fit_priors(L, f.params, f.cfg, ref, e0, f.active)
    checked = [check_frame(setup, s, cal.cfg.gate_probability, noise) for s in frames]
    gated = [c for c, _, _ in checked if c is not None]
    _, e, cov, _ = fit(BatchProblem(setup, gated, noise), ref, e0, cols, params=f.params,
                       prior_std=prior, prior_offset=centre)
    names = [f.names[i] for i in f.active if f.names[i] != TIME_OFFSET]
    k = [L.dim + j for j, i in enumerate(f.active) if f.names[i] != TIME_OFFSET]
    errors = np.array([e[f.names.index(n)] for n in names])
    dropped = (len(frames) - len(gated), sum(d for _, _, d in checked))
    return names, errors, cov[np.ix_(k, k)], dropped


def mean_nees(runs, N: int, truth: Truth) -> float:
    """Mean NEES at checkpoint N of runs over their identifiable ``names``."""
    out = []
    for r in runs:
        e = r.estimates[N] - truth.vector(r.names)
        out.append(e @ np.linalg.solve(r.cov[N], e))
    return float(np.mean(out))


def nis_total(runs) -> tuple[float, int]:
    """The NIS summed over every frame of every run, and its dof."""
    return sum(r.nis for r in runs), sum(r.nis_dof for r in runs)


def two_stage_batch(run: Run, N: int) -> np.ndarray:
    """The batch fit of Kay's equations over the first N frames of a
    two-stage run, with its filter's priors, gauge and noise model: the
    maximum-likelihood fit of the attitudes eq. (33) differences (its MA(1)
    GLS) and the least squares of eq. (38), jointly
    (:func:`onlinecal.estimators.two_stage.batch.solve_joint`), each frame's
    centroid taken given its rotation error from the switch frame on, as
    the filter takes it. The link errors over ``run.names`` (stage 1's,
    then stage 2's)."""
    from onlinecal.estimators.two_stage.batch import TranslationProblem, solve_joint
    from onlinecal.estimators.two_stage.equations import frame_of

    f = run.calibrator._filter
    setup, cfg = f.setup, f.cfg
    frames = [frame_of(setup, s, f.noise) for s in run.frames[:N]]
    s1, s2 = f.rotation, f.translation
    std = np.where(s1.cols < setup.robot.n, cfg.std_theta, cfg.std_alpha)
    switch = max(cfg.stage_switch, cfg.identification_frames(setup.motion_model))
    angles, tr = solve_joint(setup, frames, s1.cols, f.k0, std, TranslationProblem.of(s2),
                             switch - 1)
    return np.r_[angles[s1.cols], tr[:s2.nv]]


def nees_band(runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean NEES over ``runs`` runs of ``dof`` dof."""
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], runs * dof)
    return lo / runs, hi / runs


def efficient_ratios(cov, runs: int, draws: int = 20000, seed: int = 0) -> np.ndarray:
    """What the RMS / bound ratios of a Monte Carlo study would be with
    sampling noise alone: for an exactly efficient, unbiased estimator whose
    errors have covariance ``cov`` (k x k; only its correlation matters),
    ``draws`` studies of ``runs`` runs each. Returns (draws, k): the ratio of
    every parameter in every study. With 50 runs one ratio spreads by about
    ``1 / sqrt(2 runs) = 0.1``; the maximum over k parameters is larger."""
    sd = np.sqrt(np.diag(cov))
    L = np.linalg.cholesky(cov / np.outer(sd, sd))
    rng = np.random.default_rng(seed)
    out = np.empty((draws, sd.size))
    for i in range(0, draws, 1000):                   # bounded memory
        z = rng.standard_normal((min(1000, draws - i), runs, sd.size)) @ L.T
        out[i:i + z.shape[0]] = np.sqrt(np.mean(z ** 2, axis=1))
    return out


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
    P = cal.latest().covariance[layout.omega, layout.omega]    # the state starts with the motion
    return InitialisationTrial(float(np.degrees(rate)), cal.nis_sum / cal.nis_dof_sum,
                               (float(lo), float(hi)), float(np.linalg.norm(e) / np.linalg.norm(w)),
                               float(np.sqrt(e @ np.linalg.solve(P, e))))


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
