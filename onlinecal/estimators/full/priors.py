"""The full-information filter's priors and process noise (docs/model.md
section 10): the motion block from ``[filter.initial_std]`` and the link
parameters from :meth:`onlinecal.model.parameters.ParameterSet.prior_std`,
the one prior builder of every estimator.

Functions of the constant description (``layout``: the motion state's
:class:`onlinecal.model.dynamics.MotionLayout`, ``params``: the estimated
parameters, ``cfg``: the ``[filter]`` section) and the parameters in the
state (``active``, indices into ``params.names``).
"""

from __future__ import annotations

import numpy as np

from ...model.config import FilterConfig
from ...model.dynamics import MotionLayout, MotionPoint
from ...model.parameters import ParameterSet

__all__ = ["fit_priors", "initial_variances", "process_rates"]


def initial_variances(layout: MotionLayout, params: ParameterSet, cfg: FilterConfig,
                      active) -> np.ndarray:
    """The prior variances of the motion block and the parameters ``active``
    (the prior is uncorrelated)."""
    L = layout
    var = np.zeros(L.dim)
    var[L.phi], var[L.p] = cfg.std_attitude ** 2, cfg.std_position ** 2
    if L.rotating:
        var[L.omega] = cfg.std_omega ** 2
        if L.precessing:
            var[L.omega_body] = cfg.std_omega ** 2
        var[L.u] = cfg.std_centre ** 2
        for i in range(1, L.degree + 1):
            var[L.b(i)] = cfg.std_translation ** 2
    links = params.prior_std(cfg) ** 2
    return np.concatenate([var, links[active]])


def process_rates(layout: MotionLayout, params: ParameterSet, cfg: FilterConfig,
                  active) -> np.ndarray:
    """The diagonal of ``Q`` (``Q dt`` over ``dt``) of the motion block and the
    parameters ``active``: white accelerations of position, rate and the
    first translation coefficient, and ``[filter] q_link_*`` random walks of
    the links (the time offset a constant; a rate ``"auto"`` is 0 here, the
    fitted rate replaces it, :mod:`.process_noise`)."""
    L = layout
    q = np.zeros(L.dim)
    q[L.p] = cfg.q_position
    if L.rotating:
        q[L.omega] = cfg.q_omega
        if L.degree:
            q[L.b(1)] = cfg.q_translation
    angle, length = (0.0 if q == "auto" else q for q in (cfg.q_link_angle, cfg.q_link_length))
    links = params.per_parameter({"theta": angle, "alpha": angle, "a": length, "d": length,
                                  "pose_angle": angle, "pose_length": length,
                                  "time_offset": 0.0})
    return np.concatenate([q, links[active]])


def fit_priors(layout: MotionLayout, params: ParameterSet, cfg: FilterConfig,
               ref: MotionPoint, e0, active):
    """``(cols, prior_std, prior_offset)`` of the MAP fit of the early window
    started at ``(ref, e0)`` over the parameters ``active``
    (:mod:`.window_fit`): the priors of ``[filter.initial_std]``, link
    errors 0 +- std, lever and translation 0 +- std (the start's values,
    from a short window where the two trade off, only seed the solver),
    pose and rates at the start +- std (wide; the data dominate)."""
    L = layout
    cols = np.concatenate([np.arange(L.dim), L.dim + active])
    prior = np.sqrt(initial_variances(layout, params, cfg, active))
    offset = np.zeros(cols.size)
    offset[L.dim:] = -e0[active]
    if L.rotating:
        offset[L.u.start:L.dim] = -ref.x[L.u.start:]
    return cols, prior, offset
