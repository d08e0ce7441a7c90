"""Simulated device logs: an arm whose links, flange pose and world pose
are off their nominal values, measured by a pose sensor (a camera seeing a
board) or a position sensor (a tracker seeing a reflector), with known
truth.

The joint configurations come from the scenario's seed (one schedule, so
one Cramér-Rao bound per parameter); the measurement noise from
``noise_seed``, drawn exactly as the factor's residual defines it
(rotation as a left perturbation in the sensor frame, then position).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.estimators.device.fit import fit_device
from onlinecal.factors.device import DeviceFactor
from onlinecal.model.devices import DeviceSetup, Measurement
from onlinecal.model.parameters import ParameterSet
from onlinecal.model.tables import pose_table, robot_table
from onlinecal.numerics.rotations import exp_so3, transform

__all__ = ["DeviceRun", "DeviceScenario", "DeviceWorld", "build_device_world", "device_bound",
           "run_device"]


@dataclass(frozen=True)
class DeviceScenario:
    """What the device simulator builds (lengths in the robot's unit: the
    built-in panda's metres)."""
    robot: str = "panda"
    kind: str = "pose"
    sensor: str = "flange"
    samples: int = 100
    seed: int = 0
    sigma_position: float = 1e-4
    sigma_rotation: float = 1e-3
    estimate_noise: bool = False          # the setup says "auto" instead of the sigmas
    error_angle: float = 1e-3             # link errors: std of theta/alpha, rad
    error_length: float = 1e-3            # and of a/d
    pose_angle: float = 0.02              # std of the flange and world pose errors, rad
    pose_length: float = 0.01             # and their translations
    joint_range: float = 1.2              # configurations uniform in +/- this, rad
    on_flange: tuple = (0.05, 0.01, 0.15)
    in_world: tuple = (0.6, -0.5, 0.0)
    #: the arm from a URDF instead of ``robot``: ``(file, base_link, tip_link)``
    urdf: tuple | None = None
    #: a changing arm: ``((parameter, rate per second), ...)``, ``((parameter,
    #: final change), ...)`` rising as ``1 - exp(-t / warmup_time)``, and
    #: knocks ``((at, parameter, size), ...)`` (from the first frame at or after ``at`` s)
    drift_rate: tuple = ()
    drift_warmup: tuple = ()
    warmup_time: float = 1800.0
    knocks: tuple = ()
    #: ``[scenario] poses``: "random" (the schedule), or "active": each frame
    #: the configuration an ``oc.Calibrator`` of the frames so far suggests
    #: from ``pose_candidates`` of the schedule's random ones
    poses: str = "random"
    pose_candidates: int = 30
    #: what the suggestion maximises (``Calibrator.suggest``'s ``criterion``)
    pose_criterion: str = "trace"


@dataclass(frozen=True, eq=False)
class DeviceWorld:
    """``setup`` the nominal world, ``true_errors`` the parameter vector
    (``setup.parameters()`` order) that makes the data, ``q`` the schedule."""
    scenario: DeviceScenario
    setup: DeviceSetup
    true_errors: np.ndarray
    q: np.ndarray

    @property
    def t(self) -> np.ndarray:
        """The frames' times (s)."""
        return np.arange(self.q.shape[0]) * self.setup.sample_interval

    def errors_at(self, times) -> np.ndarray:
        """The true parameters at ``times`` (N, p; ``setup.parameters()``
        order): ``true_errors`` plus the drift and the knocks so far."""
        s = self.scenario
        names = self.setup.parameters().names
        times = np.asarray(times, float)
        out = np.tile(self.true_errors, (times.size, 1))
        for name, rate in s.drift_rate:
            out[:, names.index(name)] += rate * times
        for name, change in s.drift_warmup:
            out[:, names.index(name)] += change * (1.0 - np.exp(-times / s.warmup_time))
        for at, name, size in s.knocks:
            out[:, names.index(name)] += np.where(times >= at, size, 0.0)
        return out

    def truth_errors(self) -> np.ndarray:
        """The true parameters at each frame (:meth:`errors_at` of the frames' times)."""
        return self.errors_at(self.t)

    @property
    def changing(self) -> bool:
        """Whether the arm drifts or is knocked."""
        s = self.scenario
        return bool(s.drift_rate or s.drift_warmup or s.knocks)

    def changing_truth(self) -> tuple | None:
        """``(names, truth_errors)`` of a changing arm, None for a steady one."""
        if not self.changing:
            return None
        return self.setup.parameters().names, self.truth_errors()

    def noise_rng(self, noise_seed: int | None = None) -> np.random.Generator:
        """The measurement noise's stream for ``noise_seed`` (None: the scenario seed's)."""
        s = self.scenario
        return np.random.default_rng(s.seed + 1 if noise_seed is None else (s.seed, noise_seed))

    def frames(self, noise_seed: int | None = None) -> list[Measurement]:
        """The measured frames, with noise from ``noise_seed`` (None: the scenario seed)."""
        return self.measurements(self.q, self.t, self.noise_rng(noise_seed))

    def measurements(self, q, times, rng: np.random.Generator) -> list[Measurement]:
        """Measurements of the true (possibly changing) arm at configurations
        q (N, n) and times (N,), the noise drawn from ``rng``."""
        s = self.scenario
        factor = DeviceFactor(self.setup)
        if self.changing:
            Z = np.array([factor.predict(e, qk[None])[0]
                          for e, qk in zip(self.errors_at(times), q)])
        else:
            Z = factor.predict(self.true_errors, q)
        out = []
        for k, z in enumerate(Z):
            if s.kind == "pose":
                z = z.copy()
                z[:3, :3] = exp_so3(rng.normal(0.0, s.sigma_rotation, 3)) @ z[:3, :3]
                z[:3, 3] += rng.normal(0.0, s.sigma_position, 3)
            else:
                z = z + rng.normal(0.0, s.sigma_position, 3)
            out.append(Measurement(float(times[k]), q[k], z))
        return out

    @cached_property
    def gauge_errors(self) -> np.ndarray:
        """The true errors in the estimator's gauge: the ML fit of noise-free
        data (pinned parameters 0, what they stand for absorbed by the rest)."""
        return self.truth_in_gauge(None)

    def truth_in_gauge(self, free) -> np.ndarray:
        """The true errors with only the parameters ``free`` (indices; None:
        the rank test's choice over all frames) estimated: the ML fit of
        noise-free data. Where two parameters trade off exactly (parallel
        joints of a URDF arm), the rank test of a run's first frames may pin
        the other one; its truth is this with that run's active set."""
        known = dataclasses.replace(self.setup, sigma_position=self.scenario.sigma_position,
                                    sigma_rotation=self.scenario.sigma_rotation
                                    if self.setup.kind == "pose" else None)
        Z = DeviceFactor(known).predict(self.true_errors, self.q)
        clean = [Measurement(float(k), self.q[k], Z[k]) for k in range(len(Z))]
        return fit_device(known, clean, free=free).errors

    def truth_dict(self) -> dict:
        names = self.setup.parameters().names
        return {"parameters": dict(zip(names, self.true_errors.tolist())),
                "gauge": dict(zip(names, self.gauge_errors.tolist()))}


def _robot_table(s: DeviceScenario) -> dict:
    """The scenario's ``[robot]`` table: the built-in's modified-DH table, or
    the URDF's keys."""
    if s.urdf is None:
        return robot_table(oc.robots.BUILTIN[s.robot]())
    file, base_link, tip_link = s.urdf
    return {"urdf": str(Path(file).resolve()), "base_link": base_link, "tip_link": tip_link}


def _true_errors(s: DeviceScenario, params: ParameterSet, rng) -> np.ndarray:
    """Errors drawn per parameter group: link angles (theta, alpha) from
    ``error_angle``, lengths (a, d) from ``error_length``, the two poses'
    rotations and translations from ``pose_angle`` and ``pose_length``."""
    std = params.per_parameter({"theta": s.error_angle, "alpha": s.error_angle,
                                "a": s.error_length, "d": s.error_length,
                                "pose_angle": s.pose_angle, "pose_length": s.pose_length,
                                "time_offset": 0.0})
    return rng.normal(0.0, std)


def _joint_box(s: DeviceScenario, robot) -> tuple:
    """``(lower, upper)``: +/- ``joint_range``, within the arm's limits where it has them."""
    n = robot.n
    return (np.maximum(-s.joint_range, getattr(robot, "lower", np.full(n, -np.inf))),
            np.minimum(s.joint_range, getattr(robot, "upper", np.full(n, np.inf))))


def _schedule(s: DeviceScenario, robot, rng) -> np.ndarray:
    """Joint configurations uniform in :func:`_joint_box`."""
    lo, hi = _joint_box(s, robot)
    return rng.uniform(lo, hi, (s.samples, robot.n))


def _active_schedule(world: DeviceWorld, rng) -> np.ndarray:
    """``poses = "active"``: per frame, ``pose_candidates`` configurations
    uniform in :func:`_joint_box` and the one a calibrator stepped with the
    frames before picks (``Calibrator.suggest``). The frames are measured
    with the noise stream of :meth:`DeviceWorld.frames` (``noise_rng``), one frame at a
    time (its draws are per frame), so ``frames()`` gives back the very
    frames the calibrator chose from."""
    s, setup = world.scenario, world.setup
    lo, hi = _joint_box(s, setup.robot)
    noise = world.noise_rng()
    cal = oc.Calibrator(setup)
    q = np.empty((s.samples, setup.robot.n))
    for k in range(s.samples):
        pool = rng.uniform(lo, hi, (s.pose_candidates, setup.robot.n))
        pick = cal.suggest(pool, k=1, limits=(lo, hi), criterion=s.pose_criterion).indices
        q[k] = pool[pick[0]] if pick.size else pool[0]
        cal.step(world.measurements(q[k:k + 1], [k * setup.sample_interval], noise)[0])
    return q


def build_device_world(s: DeviceScenario) -> DeviceWorld:
    """The nominal setup, the true errors and the joint schedule of ``s``."""
    m = {"kind": s.kind, "sensor": s.sensor,
         "on_flange": pose_table(transform(s.on_flange, [0.0, 0.0, 0.3826834, 0.9238795])),
         "in_world": pose_table(transform(s.in_world))}
    if not s.estimate_noise:
        m["sigma_position"] = s.sigma_position
        if s.kind == "pose":
            m["sigma_rotation"] = s.sigma_rotation
    setup = DeviceSetup.from_dict({"robot": _robot_table(s), "measurement": m},
                                  "device scenario")
    rng = np.random.default_rng(s.seed)
    errors = _true_errors(s, setup.parameters(), rng)
    if s.poses == "active":
        world = DeviceWorld(s, setup, errors, np.zeros((0, setup.robot.n)))
        return dataclasses.replace(world, q=_active_schedule(world, rng))
    return DeviceWorld(s, setup, errors, _schedule(s, setup.robot, rng))


@dataclass(frozen=True)
class DeviceRun:
    """One Monte Carlo run: the online and the batch estimate of the
    estimated parameters (``active``), the online covariance, the noise
    estimated (or known) and the frames used."""
    online: np.ndarray
    batch: np.ndarray
    covariance: np.ndarray
    active: np.ndarray
    sigmas: dict
    used: list


def run_device(world: DeviceWorld, noise_seed: int, cfg=None) -> DeviceRun:
    """Calibrate one noise draw online (``oc.Calibrator``) and in batch."""
    cal = oc.Calibrator(world.setup, cfg)
    used = [f for f in world.frames(noise_seed) if cal.step(f).accepted]
    est = cal.filter
    b = fit_device(world.setup, used, sigmas=est.sigmas, start=est.e)
    if not np.array_equal(b.active, est.active):
        raise RuntimeError("online and batch pinned different parameters")
    return DeviceRun(est.e[est.active], b.errors[b.active], est.P, est.active,
                     dict(est.sigmas), used)


def device_bound(world: DeviceWorld, frames, active) -> np.ndarray:
    """Cramér-Rao 1-sigmas of ``active`` at the truth, under the true noise."""
    from onlinecal.estimators.device.fit import device_crlb
    s = world.scenario
    return device_crlb(world.setup, frames, world.gauge_errors,
                       {"sigma_position": s.sigma_position, "sigma_rotation": s.sigma_rotation},
                       active)
