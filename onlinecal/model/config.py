"""The TOML config: one file holds everything a user tunes.

``[scenario]`` describes what the simulator builds (robot, true link errors,
rig, object, motion, joint schedule, noise, sample count, seed). Every key
has a default, documented in ``demos/paper.toml``; angles are radians.
Unknown keys, wrong types, non-finite numbers and non-positive scales are
:class:`onlinecal.ConfigError` naming the file and key.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from .cameras import DISTORTIONS
from .kinematics import MOUNT_PARAMETERS, link_parameter_names
from .motion import MOTION_MODELS
from .robots import BUILTIN
from .tables import Table

__all__ = ["Config", "FilterConfig", "Scenario", "config_from_dict", "load_config"]

TRANSLATION_PROFILES = ("constant_velocity", "back_and_forth", "none")
#: ``[scenario] poses``: the schedule's own random configurations, or the
#: ones a calibrator's ``suggest`` picks from a pool of them
POSE_CHOICES = ("random", "active")
#: ``[scenario] pose_criterion`` and ``onlinecal.estimators.planning.CRITERIA``:
#: what an active pose maximises
POSE_CRITERIA = ("information", "trace")
_DEG = np.pi / 180


@dataclass(frozen=True)
class RobotChoice:
    """A built-in arm by name, or a custom modified-DH table (``model = "custom"``)."""
    model: str = "paper_arm"
    alpha: tuple | None = None
    a: tuple | None = None
    theta_offset: tuple | None = None
    d: tuple | None = None
    mount_translation: tuple | None = None
    mount_quaternion: tuple | None = None


@dataclass(frozen=True)
class Scenario:
    """What the simulator builds. Defaults: the paper's scenario (Kay 1995,
    section IV; docs/model.md section 11) with a slow constant-velocity drift so
    the object stays reachable for thousands of samples."""
    samples: int = 200
    seed: int = 0
    sample_interval: float = 1.0
    robot: RobotChoice = field(default_factory=RobotChoice)
    # true link errors: every theta/alpha, every a/d, then per-name overrides
    error_angle: float = 0.5 * _DEG
    error_length: float = 5.0
    error_values: Mapping[str, float] = field(default_factory=dict)
    # true mount (hand-eye) error (delta, d) in frame {n}, RobotModel.with_mount_error
    mount_error: tuple = (0.0,) * 6
    # stereo rig: two parallel cameras at -/+ baseline/2 along rig x
    focal_length: float = 1.0
    baseline: float = 50.0
    image_width: float = 1.0
    pixels: int = 512
    noise_px: float = 0.5
    # a log of raw pixels instead ([scenario.pixels]): 1 (the left camera) or
    # 2 cameras at the stereo rig's poses, with this lens distortion
    pixel_cameras: int = 0
    distortion: str = "none"
    distortion_coefficients: tuple = ()
    object_points: tuple = ((5.0, 5.0, 5.0), (5.0, -5.0, -5.0), (-5.0, 5.0, -5.0),
                            (-5.0, -5.0, 5.0))
    # motion
    motion_model: str = "constant_rotation"
    rotation_rate: float = 5.0 * _DEG
    rotation_axis: tuple = (1.0, 2.0, 3.0)
    body_rate: float = 0.0
    body_axis: tuple = (0.0, 0.0, 1.0)
    orientation0: tuple = (0.0, 0.0, 0.0, 1.0)
    position0: tuple = (0.0, 300.0, -50.0)
    axis_offset: tuple = (0.0, 0.0, 0.0)
    translation: str = "constant_velocity"
    velocity: tuple = (0.0, 0.0, 0.05)
    amplitude: float = 50.0
    # joint schedule: a new, widely different configuration every sample
    depth_min: float = 120.0
    depth_max: float = 180.0
    image_margin: float = 0.1
    joint_range: float = np.pi
    # the configurations visited: "random" (the schedule's), or "active"
    # (per frame, the one Calibrator.suggest picks from pose_candidates of them)
    poses: str = "random"
    pose_candidates: int = 30
    # what the active pick maximises: "information" (the expected
    # information gain) or "trace" (the expected reduction of the
    # parameters' variances normalised by their priors)
    pose_criterion: str = "trace"
    # a changing arm ([scenario.drift], [[scenario.knock]]): link and mount
    # errors moving at constant rates (per second), rising to a final change
    # with a first-order time constant (warmup_time, s), and jumps at times
    drift_rate: Mapping[str, float] = field(default_factory=dict)
    drift_warmup: Mapping[str, float] = field(default_factory=dict)
    warmup_time: float = 1800.0
    knocks: tuple = ()                    # ((at, parameter, size), ...), at in s

    @property
    def changes(self) -> bool:
        """Whether the true arm moves during the run."""
        return bool(self.drift_rate or self.drift_warmup or self.knocks)

    @property
    def image_sigma(self) -> float:
        """Per-coordinate image noise in image-plane units."""
        return self.noise_px * self.image_width / self.pixels


ESTIMATORS = ("full", "two_stage")


@dataclass(frozen=True)
class FilterConfig:
    """The calibrator's knobs (``[filter]``). Angles in radians, lengths in the
    robot's unit; process noises are spectral densities (variance per second)."""
    estimator: str = "full"
    stage_switch: int = 50                 # two_stage: sample (1-based) stage 2 starts
    identify_after: int = 0                # frames before the rank test; 0: automatic
    refit_until: int = 50                  # MAP refits at each 1.5x growth up to this many frames
    identifiability_threshold: float = 1e-4
    iterated_frames: int = 0               # IEKF on the first frames of the filter
    iterations: int = 4                    # IEKF iterations per frame
    step_budget: int = 28                  # units of deferred work a step does (docs/model.md)
    measurement_scale: float = 1.0         # the noise model's sigma / setup's image_sigma
    estimate_mount: bool = False           # add the six hand-eye (mount) errors
    estimate_time_offset: bool = False     # full, pixel cameras: the image-to-joint time offset
    time_offset_std: float = 0.05          # its prior 1-sigma, s
    # robustness (onlinecal.estimators.gating, onlinecal.estimators.health)
    gate_probability: float = 0.9999       # chi-square gate of point and frame innovations
    health_window: int = 20                # frames in the NIS consistency monitor
    recover: bool = False                  # restore the last healthy state when inconsistent
    # false-alarm probability per frame of the change test (device and full
    # estimators; onlinecal.estimators.change); 0: no test
    change_probability: float = 1e-4
    # initial standard deviations; a length left None follows the arm
    # (onlinecal.model.parameters.length_prior of its reach)
    std_theta: float = 2.0 * _DEG
    std_alpha: float = 2.0 * _DEG
    std_a: float | None = None
    std_d: float | None = None
    std_attitude: float = 0.2
    std_position: float = 20.0
    std_omega: float = 0.5
    std_centre: float = 100.0
    std_translation: float = 1.0
    std_mount_angle: float = 2.0 * _DEG
    std_mount_length: float | None = None
    # process noise spectral densities; a link rate "auto" is fitted online
    # (the full estimator, onlinecal.estimators.full.process_noise), and so
    # is the mount's with q_mount "auto" (None: it follows the link rates)
    q_omega: float = 0.0
    q_translation: float = 0.0
    q_position: float = 0.0
    q_link_angle: float | str = 0.0
    q_link_length: float | str = 0.0
    q_mount: str | None = None

    def identification_frames(self, motion_model: str | None, parameters: int = 0,
                              rows: int = 1) -> int:
        """Frames buffered before the rank test and the first fit:
        ``identify_after``, or when 0 (automatic) three frames per
        ``parameters``' worth of a full frame's ``rows``, at least 10, and 20
        for ``constant_precession``, whose space/body split 10 frames barely
        determine (a filter started there drifts off: its NIS runs high)."""
        least = 20 if motion_model == "constant_precession" else 10
        return self.identify_after or max(least, math.ceil(3 * parameters / rows))


@dataclass(frozen=True)
class Config:
    scenario: Scenario = field(default_factory=Scenario)
    filter: FilterConfig = field(default_factory=FilterConfig)


def _vector(t: Table, key, default, size):
    return tuple(t.array(key, default, shape=(size,)).tolist())


def _direction(t: Table, key, default, size):
    """A non-zero vector, kept as written (users normalise nothing; the sim does)."""
    v = _vector(t, key, default, size)
    if np.linalg.norm(v) == 0:
        t.fail(key, "must not be the zero vector")
    return v


def _robot(t: Table) -> RobotChoice:
    model = t.string("model", "paper_arm", choices=tuple(BUILTIN) + ("custom",))
    if model != "custom":
        t.done()
        return RobotChoice(model)
    cols = {k: tuple(t.array(k, shape=(None,)).tolist()) for k in ("alpha", "a")}
    n = len(cols["alpha"])
    for k in ("theta_offset", "d"):
        cols[k] = tuple(t.array(k, [0.0] * n, shape=(None,)).tolist())
    for k, v in cols.items():
        if len(v) != n:
            t.fail(k, f"has {len(v)} entries but alpha has {n}")
    m = t.sub("mount")
    mt = _vector(m, "translation", (0.0, 0.0, 0.0), 3)
    mq = _direction(m, "quaternion", (0.0, 0.0, 0.0, 1.0), 4)
    m.done()
    t.done()
    return RobotChoice(model, mount_translation=mt, mount_quaternion=mq, **cols)


def _changing_names(robot: RobotChoice) -> tuple:
    """The parameters a drift or a knock may move: the arm's link errors and the mount's."""
    n = len(BUILTIN[robot.model]().alpha) if robot.model != "custom" else len(robot.alpha)
    return link_parameter_names(n) + MOUNT_PARAMETERS


def _named_numbers(t: Table, names: tuple) -> dict:
    """A table of ``name = number`` over the parameters ``names``."""
    for k in t.data:
        if k not in names:
            t.fail(k, f"unknown parameter; valid names: {', '.join(names)}")
    out = {k: t.number(k) for k in list(t.data)}
    t.done()
    return out


def _changes(s: Table, robot: RobotChoice) -> dict:
    """``[scenario.drift]`` and ``[[scenario.knock]]`` (Scenario's changing-arm fields)."""
    names = _changing_names(robot)
    dr = s.sub("drift")
    out = dict(drift_rate=_named_numbers(dr.sub("rate"), names),
               drift_warmup=_named_numbers(dr.sub("warmup"), names),
               warmup_time=dr.number("warmup_time", Scenario.warmup_time, positive=True))
    dr.done()
    knocks = []
    for k in s.tables("knock"):
        at = k.number("at", nonnegative=True)
        name = k.string("parameter")
        if name not in names:
            k.fail("parameter", f"unknown parameter {name!r}; valid names: {', '.join(names)}")
        knocks.append((at, name, k.number("size")))
        k.done()
    out["knocks"] = tuple(sorted(knocks))
    return out


def _link_errors(e: Table, d: Scenario) -> dict:
    """``[scenario.link_errors]``: the size of the random link errors, the
    errors given by name and the mount's."""
    out = dict(error_angle=e.number("angle", d.error_angle, nonnegative=True),
               error_length=e.number("length", d.error_length, nonnegative=True))
    v = e.sub("values")
    out["error_values"] = {k: v.number(k) for k in list(v.data)}
    v.done()
    out["mount_error"] = _vector(e, "mount", d.mount_error, 6)
    e.done()
    return out


def _stereo(st: Table, d: Scenario) -> dict:
    """``[scenario.stereo]``: the image-plane stereo rig."""
    out = dict(focal_length=st.number("focal_length", d.focal_length, positive=True),
               baseline=st.number("baseline", d.baseline, positive=True),
               image_width=st.number("image_width", d.image_width, positive=True),
               pixels=st.integer("pixels", d.pixels, minimum=1),
               noise_px=st.number("noise_px", d.noise_px, positive=True))
    st.done()
    return out


def _pixel_cameras(px: Table, d: Scenario) -> dict:
    """``[scenario.pixels]``: the pixel cameras and their distortion."""
    out = dict(pixel_cameras=px.integer("cameras", d.pixel_cameras, minimum=0),
               distortion=px.string("distortion", d.distortion, choices=DISTORTIONS),
               distortion_coefficients=tuple(px.array("coefficients", [], shape=(None,))))
    if out["pixel_cameras"] > 2:
        px.fail("cameras", f"0 (image-plane stereo log), 1 or 2, got {out['pixel_cameras']}")
    px.done()
    return out


def _object(o: Table, d: Scenario) -> dict:
    """``[scenario.object]``: the object's points (at least 3)."""
    points = o.array("points", d.object_points, shape=(None, 3))
    if points.shape[0] < 3:
        o.fail("points", f"needs at least 3 points, got {points.shape[0]}")
    o.done()
    return dict(object_points=tuple(map(tuple, points.tolist())))


def _motion(m: Table, d: Scenario) -> dict:
    """``[scenario.motion]``: the object's motion."""
    out = dict(
        motion_model=m.string("model", d.motion_model, choices=MOTION_MODELS),
        rotation_rate=m.number("rotation_rate", d.rotation_rate, nonnegative=True),
        rotation_axis=_direction(m, "rotation_axis", d.rotation_axis, 3),
        body_rate=m.number("body_rate", d.body_rate, nonnegative=True),
        body_axis=_direction(m, "body_axis", d.body_axis, 3),
        orientation0=_direction(m, "orientation0", d.orientation0, 4),
        position0=_vector(m, "position0", d.position0, 3),
        axis_offset=_vector(m, "axis_offset", d.axis_offset, 3),
        translation=m.string("translation", d.translation, choices=TRANSLATION_PROFILES),
        velocity=_vector(m, "velocity", d.velocity, 3),
        amplitude=m.number("amplitude", d.amplitude, positive=True))
    m.done()
    return out


def _schedule(j: Table, d: Scenario) -> dict:
    """``[scenario.schedule]``: where the arm takes the camera."""
    out = dict(depth_min=j.number("depth_min", d.depth_min, positive=True),
               depth_max=j.number("depth_max", d.depth_max, positive=True),
               image_margin=j.number("image_margin", d.image_margin, nonnegative=True),
               joint_range=j.number("joint_range", d.joint_range, positive=True))
    if out["depth_max"] < out["depth_min"]:
        j.fail("depth_max", f"must be >= depth_min ({out['depth_min']})")
    if out["image_margin"] >= 1:
        j.fail("image_margin", "is a fraction of the half image and must be < 1")
    j.done()
    return out


def _scenario(s: Table) -> Scenario:
    d = Scenario()
    robot = _robot(s.sub("robot"))
    changes = _changes(s, robot)
    # read in this order: the first bad key is the one reported
    tables = {**_link_errors(s.sub("link_errors"), d), **_stereo(s.sub("stereo"), d),
              **_pixel_cameras(s.sub("pixels"), d), **_object(s.sub("object"), d),
              **_motion(s.sub("motion"), d), **_schedule(s.sub("schedule"), d)}
    sc = Scenario(samples=s.integer("samples", d.samples, minimum=1),
                  seed=s.integer("seed", d.seed, minimum=0),
                  sample_interval=s.number("sample_interval", d.sample_interval, positive=True),
                  poses=s.string("poses", d.poses, choices=POSE_CHOICES),
                  pose_candidates=s.integer("pose_candidates", d.pose_candidates, minimum=1),
                  pose_criterion=s.string("pose_criterion", d.pose_criterion,
                                          choices=POSE_CRITERIA),
                  robot=robot, **tables, **changes)
    s.done()
    return sc


def _filter(f: Table) -> FilterConfig:
    d = FilterConfig()
    out = dict(estimator=f.string("estimator", d.estimator, choices=ESTIMATORS),
               stage_switch=f.integer("stage_switch", d.stage_switch, minimum=2),
               identify_after=f.integer("identify_after", d.identify_after, minimum=0),
               refit_until=f.integer("refit_until", d.refit_until, minimum=0),
               iterated_frames=f.integer("iterated_frames", d.iterated_frames, minimum=0),
               iterations=f.integer("iterations", d.iterations, minimum=1),
               step_budget=f.integer("step_budget", d.step_budget, minimum=1),
               estimate_mount=f.boolean("estimate_mount", d.estimate_mount),
               estimate_time_offset=f.boolean("estimate_time_offset",
                                              d.estimate_time_offset),
               health_window=f.integer("health_window", d.health_window, minimum=2),
               recover=f.boolean("recover", d.recover))
    out["gate_probability"] = f.number("gate_probability", d.gate_probability, positive=True)
    if out["gate_probability"] >= 1:
        f.fail("gate_probability", f"must be < 1, got {out['gate_probability']}")
    out["change_probability"] = f.number("change_probability", d.change_probability,
                                         nonnegative=True)
    if out["change_probability"] >= 1:
        f.fail("change_probability", f"must be < 1, got {out['change_probability']}")
    for key in ("identifiability_threshold", "measurement_scale", "time_offset_std"):
        out[key] = f.number(key, getattr(d, key), positive=True)
    i = f.sub("initial_std")
    for key in ("theta", "alpha", "a", "d", "attitude", "position", "omega", "centre",
                "translation", "mount_angle", "mount_length"):
        default = getattr(d, f"std_{key}")
        out[f"std_{key}"] = None if default is None and not i.has(key) else \
            i.number(key, default, positive=True)
    i.done()
    out.update(_process_noise(f.sub("process_noise"), d, out["estimator"]))
    f.done()
    return FilterConfig(**out)


def _process_noise(q: Table, d: FilterConfig, estimator: str) -> dict:
    """``[filter.process_noise]``: spectral densities; the link rates and the
    mount's may be ``"auto"`` (fitted online by the full estimator)."""
    out = {f"q_{key}": q.number(key, getattr(d, f"q_{key}"), nonnegative=True)
           for key in ("omega", "translation", "position")}
    for key in ("link_angle", "link_length"):
        if isinstance(q.value(key, None), str):
            out[f"q_{key}"] = _auto(q, key, estimator, 'or a number >= 0 (variance per second)')
        else:
            out[f"q_{key}"] = q.number(key, getattr(d, f"q_{key}"), nonnegative=True)
    if q.has("mount"):
        out["q_mount"] = _auto(q, "mount", estimator, "or leave it out (the mount follows "
                                                      "link_angle and link_length)")
    q.done()
    return out


def _auto(q: Table, key: str, estimator: str, otherwise: str) -> str:
    """A process noise ``"auto"``: its key's value checked, for the full estimator only."""
    value = q.value(key)
    if value != "auto":
        q.fail(key, f'expected "auto" {otherwise}, got {value!r}')
    if estimator != "full":
        q.fail(key, f'"auto" is fitted by the full estimator; set [filter] estimator = "full" '
                    f"or give {key} a number")
    return value


def config_from_dict(data: Mapping, where: str = "config") -> Config:
    """Validate a parsed config; ``where`` names its source in errors."""
    top = Table(data, where, ConfigError)
    cfg = Config(scenario=_scenario(top.sub("scenario")), filter=_filter(top.sub("filter")))
    top.done()
    return cfg


def load_config(path=None) -> Config:
    """Read and validate a TOML config file (None: all defaults)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return config_from_dict(data, str(path))
