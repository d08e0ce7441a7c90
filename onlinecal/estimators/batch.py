"""Batch maximum-likelihood calibration over a whole log, the Cramér-Rao
bound of the same model, and the stacked Jacobian both use.

Parameters: the motion state at a reference time ``t_ref`` (``MotionLayout``,
attitude as a left error around ``R_ref``) and the link errors. Frame k is
predicted by propagating that state to ``t_k`` (``MotionLayout.propagate``,
exact) and projecting (``predict_images``); residuals are reprojection
errors whitened by the noise model (:class:`onlinecal.model.noise.NoiseModel`,
given as ``noise``; None: the rig's own ``image_sigma``). The gauge (pinned
link parameters, dependent motion columns) comes from
:func:`onlinecal.estimators.identifiability.rank_test` on the same Jacobian — one
implementation for every estimator.

The fit and the bounds take the same three things: a :class:`BatchProblem`
(setup, frames, noise model: the data), the point they start from or are
evaluated at (``ref`` and the parameter errors, a dict by name or a vector
in parameter order), and :class:`GaugeOptions` (which parameters beyond the
link errors are estimated, and the rank test's threshold)::

    problem = BatchProblem(setup, frames, noise)
    options = GaugeOptions(estimate_mount=True)
    result = calibrate_batch(problem, ref, errors, options)
    bound = crlb(problem, result.ref, result.errors, options)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import least_squares

from ..model.dynamics import MotionLayout, MotionPoint
from ..model.measurement import predict_images
from ..model.noise import NoiseModel, noise_of
from ..model.parameters import TIME_OFFSET, ParameterSet
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.rotations import exp_so3, left_jacobian
from .frame_check import coordinates
from .identifiability import DEFAULT_THRESHOLD, Identifiability, rank_test

#: smallest eigenvalue of the correlation form of the Fisher information for
#: which :func:`crlb_history` reports a bound (below: not yet determined)
CONDITION_FLOOR = 1e-12

__all__ = ["BatchProblem", "BatchResult", "GaugeOptions", "calibrate_batch", "crlb",
           "crlb_history", "gauge", "stacked_jacobian"]


@dataclass(frozen=True, eq=False)
class BatchProblem:
    """The data of a batch fit or bound: the ``setup``, its ``frames`` (in
    time order) and the noise model ``noise`` that whitens their image
    residuals (None: the rig's own ``image_sigma``)."""

    setup: Setup
    frames: Sequence[Sample]
    noise: NoiseModel | None = None

    @property
    def layout(self) -> MotionLayout:
        """The motion-state layout of the setup's motion model."""
        return MotionLayout(self.setup.motion_model, self.setup.translation_degree)


@dataclass(frozen=True)
class GaugeOptions:
    """What a batch fit or bound estimates and how its gauge is found: the
    link errors, with ``estimate_mount`` the six mount errors too, with
    ``time_offset_std`` (a prior 1-sigma, s; None: not estimated) the time
    offset (:func:`gauge`), and ``threshold``, the rank test's
    (:func:`onlinecal.estimators.identifiability.rank_test`)."""

    threshold: float = DEFAULT_THRESHOLD
    estimate_mount: bool = False
    time_offset_std: float | None = None

    def parameters(self, robot) -> ParameterSet:
        """The parameter set these options estimate for ``robot``."""
        return ParameterSet(robot, self.estimate_mount,
                            time_offset=self.time_offset_std is not None)


def stacked_jacobian(setup: Setup, layout: MotionLayout, ref: MotionPoint, errors,
                     frames: Sequence[Sample], params: ParameterSet | None = None,
                     noise: NoiseModel | None = None):
    """Whitened residuals ``(uv_measured - uv_predicted) / sigma`` of every seen
    coordinate (``sigma`` of ``noise`` times the coordinate's
    ``Sample.pixel_scale``), and their Jacobian
    ``(M, layout.dim + params.size)`` w.r.t. the error state at ``ref`` and
    the kinematic errors (``params``, default the 4n link errors, in
    parameter order)."""
    params = params or ParameterSet(setup.robot)
    robot = params.model(errors)
    sigma = noise_of(setup, noise).sigma
    rows, res = [], []
    for s in frames:
        R, x, F = layout.propagate(ref.R, ref.x, ref.t, s.t - ref.t)
        q, rate = params.joints(s, errors)
        pred = predict_images(robot, setup.rig, setup.object_points, R, x[layout.p], q,
                              params.jacobian(robot, q, errors, rate))
        z, seen = s.images, s.observed()
        H = np.concatenate([pred.H_pose @ F[:6], pred.H_link], axis=-1)[seen]
        scale = s.row_scale(seen)
        rows.append(H.reshape(-1, H.shape[-1]) / np.reshape(scale, (-1, 1)))
        res.append((z - pred.uv)[seen].ravel() / scale)
    return np.concatenate(res) / sigma, np.concatenate(rows) / sigma


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Outcome of :func:`calibrate_batch`: link errors (pinned at 0), their
    1-sigma from the Gauss-Newton covariance (None if pinned), the motion
    state at ``ref.t``, the identifiability found, chi2 and its dof."""

    errors: dict
    std: dict
    ref: MotionPoint
    identifiability: Identifiability
    chi2: float
    dof: int
    cov: np.ndarray
    free_names: tuple


def gauge(J, layout: MotionLayout, params: ParameterSet, threshold: float,
          time_offset_std: float | None = None) -> Identifiability:
    """The rank test of ``J`` (:func:`stacked_jacobian`'s columns), the time
    offset (when ``params`` has it) pinned unless the data determine it
    better than its prior 1-sigma ``time_offset_std``."""
    informed = {TIME_OFFSET: time_offset_std} if params.time_offset else None
    return rank_test(J, layout.names, params.names, threshold, params.priority, informed)


def _free_columns(layout, names, ident, motion_all=False):
    motion = [k for k, n in enumerate(layout.names) if motion_all or n not in ident.motion_null]
    links = [layout.dim + k for k, n in enumerate(names) if ident.identifiable[n]]
    return np.array(motion + links)


def fit(problem: BatchProblem, ref: MotionPoint, e0, cols, params: ParameterSet | None = None,
        *, prior_std=None, prior_offset=None, max_nfev: int = 50):
    """Gauss-Newton/Levenberg-Marquardt over the columns ``cols`` of the error
    state (motion block at ``ref.t``, then the kinematic errors of
    ``params``, default the 4n link errors) of ``problem``'s frames,
    started at ``(ref, e0)``, the residuals whitened by ``problem.noise``.
    With ``prior_std`` (one per column) the fit is the MAP estimate under a
    Gaussian prior centred at ``start + prior_offset`` (default: the
    start). Returns ``(point, errors, cov, whitened_residuals)``; ``cov``
    over ``cols``."""
    setup, frames, noise = problem.setup, problem.frames, problem.noise
    layout = problem.layout
    m = layout.dim
    n_all = m + len(e0)

    def unpack(theta):
        full = np.zeros(n_all)
        full[cols] = theta
        R = exp_so3(full[:3]) @ ref.R
        x = ref.x + full[:m]
        x[:3] = 0.0
        return full, MotionPoint(ref.t, R, x), e0 + full[m:]

    prior = None if prior_std is None else 1.0 / np.asarray(prior_std, float)
    centre = np.zeros(cols.size) if prior_offset is None else np.asarray(prior_offset, float)

    last = {}

    def evaluate(theta):
        # the solver asks for the Jacobian at the point whose residual it
        # just computed: one model evaluation serves both
        key = theta.tobytes()
        if last.get("key") != key:
            full, point, e = unpack(theta)
            r, Jt = stacked_jacobian(setup, layout, point, e, frames, params, noise)
            Jt[:, :3] = Jt[:, :3] @ left_jacobian(full[:3])
            last.update(key=key, r=-r, J=Jt[:, cols])
        return last["r"], last["J"]

    def fun(theta):
        r = evaluate(theta)[0]
        return r if prior is None else np.concatenate([r, prior * (theta - centre)])

    def jac(theta):
        Jt = evaluate(theta)[1]
        return Jt if prior is None else np.vstack([Jt, np.diag(prior)])

    sol = least_squares(fun, np.zeros(cols.size), jac=jac, method="lm", x_scale="jac",
                        xtol=1e-12, ftol=1e-12, max_nfev=max_nfev)
    _, point, e = unpack(sol.x)
    Jf = jac(sol.x)
    cov = np.linalg.inv(Jf.T @ Jf)
    return point, e, 0.5 * (cov + cov.T), sol.fun


def _gauged(problem: BatchProblem, ref: MotionPoint, errors, options: GaugeOptions):
    """``(layout, params, e, J, ident, cols)``: the parameters ``options``
    estimate, ``errors`` as their vector, the whitened Jacobian of
    ``problem`` at ``(ref, e)``, the gauge the rank test finds in it and
    the free columns of that gauge."""
    setup, layout = problem.setup, problem.layout
    params = options.parameters(setup.robot)
    e = params.vector(errors)
    _, J = stacked_jacobian(setup, layout, ref, e, problem.frames, params, problem.noise)
    ident = gauge(J, layout, params, options.threshold, options.time_offset_std)
    return layout, params, e, J, ident, _free_columns(layout, params.names, ident)


def calibrate_batch(problem: BatchProblem, ref: MotionPoint, errors=None,
                    options: GaugeOptions | None = None, *, max_nfev: int = 50) -> BatchResult:
    """Maximum-likelihood fit of every frame's image points of ``problem``
    (scipy ``least_squares``, analytic Jacobian, at most ``max_nfev``
    evaluations), started from ``ref`` and ``errors`` (a dict by name,
    default 0), over the parameters ``options`` estimate (default
    ``GaugeOptions()``: the link errors), with the gauge found by the
    rank test at the start. Its 1-sigmas are those of ``problem.noise``."""
    layout, params, e0, _, ident, cols = _gauged(problem, ref, {} if errors is None else errors,
                                                 options or GaugeOptions())
    names = params.names
    point, e, cov, res = fit(problem, ref, e0, cols, params, max_nfev=max_nfev)
    m = layout.dim
    sd = np.sqrt(np.diag(cov))
    free_names = tuple(layout.names[c] if c < m else names[c - m] for c in cols)
    std = {n: None for n in names}
    for k, c in enumerate(cols):
        if c >= m:
            std[names[c - m]] = float(sd[k])
    errors_out = {n: (float(e[i]) if ident.identifiable[n] else 0.0) for i, n in enumerate(names)}
    chi2 = float(res @ res)
    return BatchResult(errors_out, std, point, ident, chi2, res.size - cols.size, cov,
                       free_names)


def crlb(problem: BatchProblem, ref: MotionPoint, errors,
         options: GaugeOptions | None = None) -> dict:
    """Cramér-Rao standard deviation of every parameter ``options`` estimate
    (default ``GaugeOptions()``: the link errors; None if pinned) for
    ``problem``'s setup and frames, at the true (or estimated) point
    ``ref`` and ``errors`` (dict or vector): the inverse Fisher information
    ``(J^T J)^-1`` of the image residuals whitened by ``problem.noise``
    (proportional to its sigma) over the gauge-fixed parameters (None too
    where the frames do not determine the parameters)."""
    history = crlb_history(problem, ref, errors, [len(problem.frames)], options)
    return {n: None if v is None or not np.isfinite(v[0]) else float(v[0])
            for n, v in history.items()}


def crlb_history(problem: BatchProblem, ref: MotionPoint, errors, counts: Sequence[int],
                 options: GaugeOptions | None = None) -> dict:
    """The bound of :func:`crlb` after the first ``counts[j]`` frames of
    ``problem``, for every j:
    name -> array of standard deviations (NaN where those frames do not yet
    determine the parameters), or None where the gauge of all frames pins it.

    One stacked Jacobian of all frames; the Fisher information of each prefix
    is a running sum of per-frame blocks, so the whole history costs about
    one :func:`crlb`."""
    layout, params, _, J, _, cols = _gauged(problem, ref, errors, options or GaugeOptions())
    names = params.names
    J = J[:, cols]
    rows = np.cumsum([0] + [coordinates([s]) for s in problem.frames])
    links = [(k, names[c - layout.dim]) for k, c in enumerate(cols) if c >= layout.dim]
    sd = np.full((len(counts), len(links)), np.nan)
    info, done = np.zeros((cols.size, cols.size)), 0
    for j, count in enumerate(counts):
        block = J[rows[done]:rows[count]]
        info += block.T @ block
        done = count
        # scale-free test: the correlation form of the information must be
        # well conditioned (columns mix radians and lengths)
        scale = np.sqrt(np.diag(info))
        if not np.all(scale > 0):
            continue
        corr = info / np.outer(scale, scale)
        if np.linalg.eigvalsh(corr)[0] <= CONDITION_FLOOR:
            continue
        inv = cho_solve(cho_factor(corr), np.eye(cols.size)) / np.outer(scale, scale)
        sd[j] = np.sqrt(np.diag(inv)[[k for k, _ in links]])
    out = {n: None for n in names}
    for i, (_, name) in enumerate(links):
        out[name] = sd[:, i]
    return out
