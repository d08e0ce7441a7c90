"""Change detection on the innovations: a generalised likelihood ratio
(GLR) test against a jump in one parameter.

Hypothesis ``(o, j)``: from frame ``o`` of the last ``W`` frames on,
parameter ``j`` is ``d`` larger than before. With the frames' whitened
Jacobians ``A_i`` and whitened residuals ``r_i`` at the no-change estimate
(the MAP fit of every frame, covariance ``P``), the jump enters the
frames from ``o`` on as the extra regressor ``u = A_i e_j``; its
maximum-likelihood size and twice the log likelihood ratio are::

    G = sum_{i >= o} A_i^T r_i,      M = sum_{i >= o} A_i^T A_i
    C_j = M_jj - (M P M)_jj          (u's part the other parameters cannot fit)
    d_j = G_j / C_j,   std_j = C_j^-1/2,   l_j = G_j^2 / C_j

(the signature of the jump through the filter: ``M P M`` is what the fit,
having absorbed the changed frames, takes of it). Without a change each
``l`` is chi-square with one degree of freedom. A filter gets the same
sums from its innovations, the jump's signature carried through its error
dynamics (:mod:`onlinecal.estimators.full.changes`): :func:`hypotheses`
takes the sums of either form, and one rule decides.

The rule: a change is declared when

- ``max l`` exceeds the chi-square(1) quantile at ``change_probability /
  (W k)`` (Bonferroni over the ``W`` onsets and ``k`` parameters: at most
  ``change_probability`` false alarms per frame);
- the jump explains the last frames: what it leaves of their whitened
  squares passes the chi-square gate (``[filter] gate_probability``) of
  their rows less one. A gross outlier, which no single parameter
  explains, stays an outlier, and a noise model that does not fit the data
  (every frame off, before a jump as after it) rarely makes a change;
- it changes ``CONFIRM`` frames at least: one frame off is as much an
  outlier as a change (a constant offset of the sensor's position is a
  jump of its pose);
- and the best parameter explains the data better than every other one
  by ``SEPARATION`` (odds of 100:1, ``l_best - l_other >= 2 ln 100``). An
  alarm that does not yet single out one parameter waits for more frames,
  at most ``W``; then the best one is named.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from scipy.stats import chi2

from .gating import threshold as gate_threshold

__all__ = ["CONFIRM", "SEPARATION", "WINDOW", "Hypotheses", "Jump", "best_jump", "change_record",
           "change_threshold", "hypotheses", "jump_statistics"]

#: onsets searched: the jump starts within the last WINDOW frames
WINDOW = 10
#: frames a jump must explain: one frame off is an outlier as much as a change
CONFIRM = 2
#: twice the log odds by which the named parameter beats every other one (100:1)
SEPARATION = 2.0 * math.log(100.0)


@functools.lru_cache(maxsize=64)
def change_threshold(probability: float, candidates: int) -> float:
    """The test's threshold on ``l``: the chi-square(1) quantile at
    ``probability / candidates`` (inf when ``probability`` is 0: no test).
    Cached: a filter asks for the same few every frame, and a quantile
    costs more than the rest of its test."""
    if probability <= 0 or candidates <= 0:
        return math.inf
    return float(chi2.isf(probability / candidates, 1))


class Hypotheses(NamedTuple):
    """Every hypothesis of the last frames (:func:`jump_statistics`), each
    (W, k): onset (row, counted from the oldest frame) by parameter
    (column). ``l`` the GLR statistic, ``size`` and ``std`` the jump and its
    1-sigma, ``shift`` the change of the parameter's own estimate before
    the jump (the no-change fit had absorbed part of it), ``left`` the
    whitened squares of the frames left after the jump, ``rows`` the
    frames' rows (int) and ``frames`` (W,) the frames from each onset on."""
    l: np.ndarray
    size: np.ndarray
    std: np.ndarray
    shift: np.ndarray
    left: np.ndarray
    rows: int
    frames: np.ndarray


def jump_statistics(A: list, r: list, P: np.ndarray, candidates: int | None = None
                    ) -> Hypotheses:
    """The hypotheses of a jump in the frames ``A``, ``r`` (per-frame
    whitened Jacobians (m_i, k) and residuals (m_i,) at the no-change
    estimate of covariance ``P``, oldest first; module doc) of each of the
    first ``candidates`` unknowns (None: all). A parameter the frames from
    an onset on do not see has ``l`` 0 and ``std`` inf."""
    g = np.array([Ai.T @ ri for Ai, ri in zip(A, r)])
    B = np.array([Ai.T @ Ai for Ai in A])
    G = np.cumsum(g[::-1], axis=0)[::-1]
    M = np.cumsum(B[::-1], axis=0)[::-1]
    squares = sum(float(ri @ ri) for ri in r)
    PM = (P @ M)[:, :, :candidates]
    M = M[:, :, :candidates]
    G = G[:, :candidates]
    diag = np.diagonal(M[:, :candidates], axis1=1, axis2=2)
    C = diag - np.sum(PM * M, axis=1)           # (M P M)_jj, M and P symmetric
    return hypotheses(G, C, diag, np.diagonal(PM[:, :candidates], axis1=1, axis2=2),
                      squares, sum(ri.size for ri in r))


def hypotheses(G, C, raw, absorbed, squares: float, rows: int) -> Hypotheses:
    """The hypotheses from their sums, each (W, k) over onsets (oldest
    first) by parameters: ``G`` and ``C`` (module doc), ``raw`` the
    parameter's own information in the same frames (``M_jj``: a jump whose
    ``C`` is below ``1e-9 raw`` is one the estimate absorbs, not seen) and
    ``absorbed`` the share of a jump the no-change estimate of the
    parameter took up (``(P M)_jj``); ``squares`` and ``rows`` the frames'
    whitened squares and rows. Every form of the test (the fit of every
    frame above, the filter's innovations in
    :mod:`onlinecal.estimators.full.changes`) ends here."""
    seen = C > 1e-9 * np.maximum(raw, 1e-300)
    C = np.where(seen, C, 1.0)
    d = np.where(seen, G / C, 0.0)
    l = np.where(seen, G ** 2 / C, 0.0)
    return Hypotheses(l, d, np.where(seen, 1.0 / np.sqrt(C), np.inf), -absorbed * d,
                      squares - l, rows, np.arange(G.shape[0], 0, -1))


class Jump(NamedTuple):
    """The best hypothesis: ``onset`` (row of :class:`Hypotheses`),
    ``parameter`` (column), its statistic, size, 1-sigma and shift, and
    whether it is ``separated`` from every other parameter (module doc)."""
    onset: int
    parameter: int
    statistic: float
    size: float
    std: float
    shift: float
    separated: bool


def best_jump(h: Hypotheses, probability: float, gate_probability: float) -> Jump | None:
    """The most likely jump that fires the test at false-alarm
    ``probability`` per frame, explains the frames (what it leaves passes
    the chi-square gate at ``gate_probability``) and changes ``CONFIRM`` or
    more of them, or None (module doc)."""
    threshold = change_threshold(probability, h.l.size)
    if h.l.max() <= threshold:                      # no hypothesis fires: the common frame
        return None
    limit = gate_threshold(max(h.rows - 1, 1), gate_probability)
    l = np.where((h.left <= limit) & (h.frames[:, None] >= CONFIRM), h.l, 0.0)
    if l.max() <= threshold:
        return None
    o, j = np.unravel_index(int(np.argmax(l)), l.shape)
    others = np.delete(h.l.max(axis=0), j)
    runner_up = float(others.max()) if others.size else 0.0
    return Jump(int(o), int(j), float(l[o, j]), float(h.size[o, j]), float(h.std[o, j]),
                float(h.shift[o, j]), bool(l[o, j] - runner_up >= SEPARATION))


def change_record(name: str, jump: Jump, lag: int, t: float) -> dict:
    """``est.change`` without its frame: the parameter, the jump and its
    1-sigma, ``lag`` (frames the estimator received from the first changed
    one to this one) and ``t`` (the first changed frame's time)."""
    return {"parameters": [name], "size": {name: jump.size}, "std": {name: jump.std},
            "lag": lag, "t": t}
