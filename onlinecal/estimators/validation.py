"""Held-out validation (docs/formats.md "Held-out validation"): every
round(1/F)-th frame is kept out of the estimate and only scores it, with
the nominal arm before (link errors 0; what is not the arm fitted alone
to the frames the calibration used, by least squares to convergence
with no gate: a device's two poses, or a camera log's object motion and,
when it is estimated, the mount) and the calibrated arm after.
"""

from __future__ import annotations

import numpy as np

from ..errors import OnlinecalError
from ..factors.device import DeviceFactor
from ..model.devices import DeviceSetup
from ..model.dynamics import MotionLayout, MotionPoint
from ..model.measurement import predict_images
from ..model.noise import NoiseModel
from ..model.parameters import ParameterSet
from ..model.setup import Setup
from .batch import BatchProblem, fit, stacked_jacobian
from .device.fit import fit_device
from .identifiability import rank_test

__all__ = ["NOMINAL", "device_scores", "held_out", "image_scores", "nominal_fit",
           "nominal_motion"]

#: the nominal motion fit's evaluation cap, far above what it takes to converge
NOMINAL_EVALUATIONS = 500

#: what "before" is (``result.json`` ``validation.before``), per kind of log
NOMINAL = {
    "device": "nominal arm (link errors 0), the two device poses fitted alone to the used "
              "frames by least squares to convergence, no gate",
    "camera": "nominal arm (link errors 0), the object motion (and the mount when estimated) "
              "fitted alone to the used frames by least squares to convergence, no gate",
}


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
    """Errors of the nominal arm (link errors 0) with only the device poses
    fitted: least squares over every frame given, whitened by the noise
    groups' sigmas (those ``"auto"`` estimated with them), iterated to
    convergence, with no gate, so that no frame the nominal arm explains
    badly is left out of its score (``NOMINAL``)."""
    params = setup.parameters()
    free = np.arange(params.link_size, params.size)
    return fit_device(setup, frames, free=free, threshold_rank=cfg.identifiability_threshold,
                      gate_probability=1.0).errors


def device_scores(setup: DeviceSetup, frames, errors) -> dict:
    """RMS over ``frames`` of the distance between measured and predicted
    target positions and, for poses, of the rotation angle between them."""
    factor = DeviceFactor(setup)
    q = np.array([f.q for f in frames])
    z = np.array([f.z for f in frames])
    r = factor.residual(z, factor.predict(errors, q))
    out = {"rms_position": float(np.sqrt(np.mean(np.sum(r[:, -3:] ** 2, axis=1))))}
    if setup.kind == "pose":
        out["rms_rotation"] = float(np.sqrt(np.mean(np.sum(r[:, :3] ** 2, axis=1))))
    return out


def nominal_motion(setup: Setup, frames, ref: MotionPoint, noise: NoiseModel, threshold: float,
                   estimate_mount: bool) -> tuple[MotionPoint, np.ndarray]:
    """The object motion (and the mount, when it is estimated) fitted alone
    to a camera log's frames with the link errors held at 0, from ``ref``;
    returns the motion point and the parameter vector (links 0)."""
    problem = BatchProblem(setup, frames, noise)
    layout = problem.layout
    params = ParameterSet(setup.robot, estimate_mount)
    e0 = np.zeros(params.size)
    _, J = stacked_jacobian(setup, layout, ref, e0, frames, params, noise)
    ident = rank_test(J, layout.names, params.names, threshold, params.priority)
    motion = [k for k, n in enumerate(layout.names) if n not in ident.motion_null]
    mount = [layout.dim + k for k, n in enumerate(params.names)
             if n in params.priority and ident.identifiable[n]]
    point, e, _, _ = fit(problem, ref, e0, np.array(motion + mount), params,
                         max_nfev=NOMINAL_EVALUATIONS)
    return point, e


def image_scores(setup: Setup, frames, point: MotionPoint, params: ParameterSet,
                 errors) -> dict:
    """RMS over the seen points of ``frames`` (every camera) of the distance
    between measured and predicted image points, in the setup's image
    units, with the motion ``point`` propagated to each frame's time (and
    the joint angles at the estimated time offset, when ``params`` has it)."""
    layout = MotionLayout(setup.motion_model, setup.translation_degree)
    arm = params.model(errors)
    sq = []
    for s in frames:
        R, x, _ = layout.propagate(point.R, point.x, point.t, s.t - point.t)
        q, _ = params.joints(s, errors)
        uv = predict_images(arm, setup.rig, setup.object_points, R, x[layout.p], q).uv
        d = s.images - uv
        seen = ~np.isnan(d).any(axis=-1)
        sq.append(np.sum(d[seen] ** 2, axis=-1))
    return {"rms_pixels": float(np.sqrt(np.mean(np.concatenate(sq))))}
