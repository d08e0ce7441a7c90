"""What every factor gives the calibrator and the estimators, and the
checks of a raw frame's fields that all of them share.

A factor is one sensor's measurement model (docs/architecture.md): the
frame it takes (``validate``: a raw frame to a checked float64 copy, or
the reason it cannot be used), the estimators that can use it and the
config they need (``estimators``, ``check_config``), its noise model, its
part of a checkpoint (``window_record`` / ``window_frames``: the frames an
estimator keeps) and the kernels it loads at construction. Its
linearisation (prediction, Jacobian rows, whitening) is the workspace it
makes for an estimator's parameters (``workspace``), with the rows a gate
treats as one unit (``gate_units``).
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError
from ..model.config import FilterConfig
from ..model.noise import NoiseModel
from ..model.parameters import ParameterSet

__all__ = ["CameraFactor", "Factor", "check_mount", "joint_rates", "numbers", "time_order"]


@runtime_checkable
class Factor(Protocol):
    """One sensor's measurement model behind the calibrator (module doc).

    ``kind``: a word for the sensor (``stereo``, ``pixels``, ``pose``,
    ``position``); ``estimators``: the ``[filter] estimator`` values that can
    use it (``device`` for the device filter, whatever the config says)."""

    kind: str
    estimators: tuple[str, ...]

    @property
    def meas_dim(self) -> int:
        """The measurement size of a full frame."""

    def check_config(self, cfg: FilterConfig) -> None:
        """Raise :class:`onlinecal.ConfigError` naming the key when ``cfg``
        asks for what this sensor cannot give."""

    def estimator(self, cfg: FilterConfig) -> str:
        """The estimator that runs this sensor's frames under ``cfg``."""

    def validate(self, raw, last_t: float | None) -> tuple[str | None, object]:
        """``(reason, frame)``: why ``raw`` cannot be used (one of
        ``onlinecal.calibrator.REJECTION_REASONS``), or None and a checked
        float64 copy of it (the caller may reuse its buffers); ``last_t``
        the time stamp of the last frame used (None: none yet)."""


def numbers(value, shape) -> np.ndarray | float | None:
    """``value`` as a float64 copy of ``shape`` (a float for shape ()), or None
    unless it is real numbers (bool, complex, object, strings and ragged lists
    are not)."""
    if type(value) is np.ndarray and value.dtype == np.float64:    # the usual frame
        return value.copy() if value.shape == shape else None
    if type(value) is float and shape == ():
        return value
    try:
        a = np.asarray(value)
    except Exception:                      # anything a caller passes; none may escape step()
        return None
    if a.dtype.kind not in "iuf" or a.shape != shape:
        return None
    return np.array(a, dtype=float)


def joint_rates(s, shape) -> tuple[str | None, tuple]:
    """``(reason, (qdot, qddot, joints_at))`` of a frame for the time
    offset's model: the joint velocity it needs, the acceleration it takes
    when given (None if not) and the time its joints are of
    (``Sample.joints_at``); ``reason`` ``bad_shape`` or ``non_finite`` when
    they are unusable."""
    qdot = numbers(getattr(s, "qdot", None), shape)
    given = getattr(s, "qddot", None)
    qddot = None if given is None else numbers(given, shape)
    at = numbers(getattr(s, "joints_at", 0.0), ())
    if qdot is None or at is None or (given is not None and qddot is None):
        return "bad_shape", ()
    if not (np.all(np.isfinite(qdot)) and math.isfinite(at)) \
            or (qddot is not None and not np.all(np.isfinite(qddot))):
        return "non_finite", ()
    return None, (qdot, qddot, float(at))


def time_order(t: float, last_t: float | None) -> bool:
    """Whether ``t`` comes after the last used frame's stamp (always, before one)."""
    return last_t is None or t > last_t


def check_mount(cfg: FilterConfig) -> None:
    """``[filter] estimate_mount`` needs the full estimator, for every sensor."""
    if cfg.estimate_mount and cfg.estimator != "full":
        raise ConfigError(f"[filter] estimate_mount: the {cfg.estimator} estimator keeps the "
                          "mount known; set estimator = \"full\" or estimate_mount = false")


class CameraFactor:
    """What the two camera factors (stereo points, pixel cameras) share: the
    rig's image-noise model, the link errors (then the mount's six with
    ``[filter] estimate_mount``) and the config checks of both."""

    def __init__(self, setup):
        self.setup = setup
        self._q_shape = (setup.robot.n,)

    def noise(self, cfg: FilterConfig) -> NoiseModel:
        return NoiseModel.from_setup(self.setup, cfg)

    def parameters(self, cfg: FilterConfig) -> ParameterSet:
        return ParameterSet(self.setup.robot, cfg.estimate_mount)

    def check_config(self, cfg: FilterConfig) -> None:
        check_mount(cfg)
        if cfg.estimate_time_offset and cfg.estimator != "full":
            raise ConfigError(f"[filter] estimate_time_offset: the {cfg.estimator} estimator "
                              "keeps the time stamps as given; set estimator = \"full\" with a "
                              "[[camera]] setup, or estimate_time_offset = false")
