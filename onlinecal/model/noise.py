"""The calibrator's model of the image noise, built once and handed to
every part that weighs, gates or bounds image points.

This is the noise the calibrator *assumes*, not the data's: setup.toml's
``[stereo] image_sigma`` states the rig's noise, and ``[filter]
measurement_scale`` multiplies it (a looser or tighter model than the
rig's). Its consumers: the whitened residuals of the MAP fits, the batch
fit and the Cramér-Rao bound (:mod:`onlinecal.estimators.batch`), the per-frame pose
test and the early window's screening (:mod:`onlinecal.estimators.frame_check`), the
reconstruction covariance of a frame (:func:`onlinecal.model.reconstruction.reconstruct_pose`,
the two-stage estimator's measurement noise), and the full-information
filter's measurement noise, whose innovation covariance sets its gates and
NIS. The simulator draws its noise from the rig's ``image_sigma`` itself.

A ``[cameras] pixel_sigma = "auto"`` rig states no noise: its model starts
at ``AUTO_SIGMA`` and is ``estimated``, and the full-information filter
replaces it with its own estimate as the data arrive
(:mod:`onlinecal.estimators.full.variance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ConfigError
from .config import Config, FilterConfig
from .setup import Setup

__all__ = ["AUTO_SIGMA", "NoiseModel", "noise_of"]

#: pixels: the noise an "auto" rig's model assumes until the first fit of
#: the early window estimates it; above a corner detector's usual error
#: (0.1-0.5 px), so the per-frame pose test before that fit rejects no
#: clean frame of such a detector
AUTO_SIGMA = 1.0


@dataclass(frozen=True)
class NoiseModel:
    """White Gaussian image noise: every image coordinate (u and v of each
    point, in the left and the right camera) independent, zero mean, with
    standard deviation ``sigma`` in image-plane units (those of the rig's
    ``focal_length``).

    Build it with :meth:`from_setup`; the estimators, gates and bounds take
    it rather than reading ``setup.rig.image_sigma``. ``estimated``: the
    rig states no noise (``"auto"``) and ``sigma`` is an estimate.
    """

    sigma: float
    estimated: bool = False

    def __post_init__(self):
        try:
            sigma = float(self.sigma)
        except (TypeError, ValueError):
            sigma = math.nan
        if not (math.isfinite(sigma) and sigma > 0):
            raise ConfigError(f"noise model: sigma must be a positive finite number, "
                              f"got {self.sigma!r}")
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def from_setup(cls, setup: Setup, cfg: Config | FilterConfig | None = None) -> NoiseModel:
        """The model of a setup under a config: ``sigma = setup.rig.image_sigma
        * [filter] measurement_scale`` (``cfg`` a :class:`onlinecal.Config`,
        its ``filter`` section, or None: scale 1, the rig's own noise); an
        "auto" rig's starts at ``AUTO_SIGMA``, ``estimated``."""
        fc = cfg.filter if isinstance(cfg, Config) else (cfg or FilterConfig())
        if setup.rig.image_sigma is None:
            if fc.measurement_scale != 1.0:
                raise ConfigError("[filter] measurement_scale: scales a stated noise, and "
                                  "[cameras] pixel_sigma is \"auto\" (estimated); remove "
                                  "measurement_scale or state pixel_sigma")
            return cls(AUTO_SIGMA, estimated=True)
        return cls(setup.rig.image_sigma * fc.measurement_scale)

    @property
    def variance(self) -> float:
        """``sigma ** 2``, the variance of one image coordinate."""
        return self.sigma ** 2


def noise_of(setup: Setup, noise: NoiseModel | None) -> NoiseModel:
    """``noise``, or when None the setup's own (``NoiseModel.from_setup(setup)``,
    scale 1): the default of the functions that take an optional model."""
    return NoiseModel.from_setup(setup) if noise is None else noise
