"""Held-out validation (docs/formats.md "Held-out validation"): every
round(1/F)-th frame is kept out of the estimate and only scores it, with
the nominal arm (its device poses fitted alone) before and the calibrated
arm after.
"""

from __future__ import annotations

import numpy as np

from ..errors import OnlinecalError
from ..model.devices import DeviceSetup
from .device.fit import fit_device

__all__ = ["device_scores", "held_out", "nominal_fit"]


def held_out(n_frames: int, fraction: float) -> np.ndarray:
    """Mask of the held-out frames: k % K == K - 1 with K = round(1 / fraction)."""
    if not 0 < fraction < 1:
        raise OnlinecalError(f"--holdout {fraction}: expected a fraction between 0 and 1")
    K = round(1 / fraction)
    if K < 2:
        raise OnlinecalError(f"--holdout {fraction}: keeps every frame out (round(1/F) = {K}); "
                             "use a fraction <= 0.5")
    return np.arange(n_frames) % K == K - 1


def nominal_fit(setup: DeviceSetup, frames, cfg) -> np.ndarray:
    """Errors of the nominal arm with only the device poses fitted (link errors 0)."""
    free = np.arange(4 * setup.robot.n, setup.parameters().size)
    return fit_device(setup, frames, free=free, threshold_rank=cfg.identifiability_threshold,
                      gate_probability=cfg.gate_probability).errors


def device_scores(setup: DeviceSetup, frames, errors) -> dict:
    """RMS over ``frames`` of the distance between measured and predicted
    target positions and, for poses, of the rotation angle between them."""
    factor = setup.factor()
    q = np.array([f.q for f in frames])
    z = np.array([f.z for f in frames])
    r = factor.residual(z, factor.predict(errors, q))
    out = {"rms_position": float(np.sqrt(np.mean(np.sum(r[:, -3:] ** 2, axis=1))))}
    if setup.kind == "pose":
        out["rms_rotation"] = float(np.sqrt(np.mean(np.sum(r[:, :3] ** 2, axis=1))))
    return out
