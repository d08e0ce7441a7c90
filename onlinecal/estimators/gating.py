"""Chi-square gating of a stereo frame's innovation (Bar-Shalom et al. 2001,
section 5.4.2: validation gate).

The innovation of one frame is ordered as the filters stack it,
``(camera 2, point m, coordinate 2)`` raveled, so point j owns the four
entries ``[2j, 2j + 1, 2m + 2j, 2m + 2j + 1]`` (u, v left, then u, v right).

Policy (one frame):

1. Per point: ``nis_j = y_j^T S_jj^-1 y_j`` against the chi2(4) quantile of
   the gate probability, ``S_jj`` the 4x4 block of the innovation
   covariance. A point beyond it is a gross outlier (a mismatched feature).
2. The bad points are dropped when fewer than half the points are bad and
   at least ``min_points`` remain; otherwise the frame is ``outlier_frame``
   (frame-wide garbage, or a bad joint reading that moves every point).
3. The frame NIS over the kept points against the chi2(4 m_kept) quantile:
   beyond it the frame is ``outlier_frame`` too.

A frame of pixel cameras is gated the same way per (camera, point)
observation, its two entries against chi2(2).

Marginal per-point tests are not contaminated by an outlier elsewhere in the
frame (each uses only its own block), so one pass suffices.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import gammaincinv

from ..factors.stereo import point_rows
from ..numerics.spd import SPDFactor

__all__ = ["GateResult", "gate_frame", "threshold"]


@lru_cache(maxsize=256)
def threshold(dof: int, probability: float) -> float:
    """The chi-square quantile ``chi2.ppf(probability, dof)``, by the special
    function it evaluates (``2 gammaincinv(dof / 2, probability)``): the same
    number without ``scipy.stats``' argument handling, which costs far more
    than the function (a new window size in the early window's screening
    asks for new quantiles inside a step)."""
    return float(2.0 * gammaincinv(0.5 * dof, probability))


@dataclass(frozen=True, eq=False)
class GateResult:
    """``keep`` (m,) bool over the points given; ``nis``/``dof`` of the frame
    over the kept points; ``reason`` ``"outlier_frame"`` or None;
    ``point_nis`` (m,) the per-point values."""

    keep: np.ndarray
    nis: float
    dof: int
    reason: str | None
    point_nis: np.ndarray

    @property
    def dropped(self) -> int:
        return int(self.keep.size - self.keep.sum())


def gate_frame(y, S, probability: float, min_points: int = 3, rows=None) -> GateResult:
    """Gate one frame's innovation ``y`` with covariance ``S`` (policy in the
    module doc). ``rows`` (m, b): each gated unit's entries (default
    :func:`onlinecal.factors.stereo.point_rows`, a stereo point's four;
    :func:`onlinecal.factors.pixels.observation_rows` for
    pixel cameras), tested against chi2(b). Non-finite values count as
    beyond the gate."""
    y, S = np.asarray(y, float), np.asarray(S, float)
    rows = point_rows(y.size // 4) if rows is None else rows
    m, b = rows.shape
    with np.errstate(over="ignore", invalid="ignore"):
        yj = y[rows]
        Sj = S[rows[:, :, None], rows[:, None, :]]
        try:
            point_nis = np.einsum("pi,pi->p", yj, np.linalg.solve(Sj, yj[..., None])[..., 0])
        except np.linalg.LinAlgError:
            point_nis = np.full(m, np.inf)
    point_nis = np.where(np.isfinite(point_nis), point_nis, np.inf)
    keep = point_nis <= threshold(b, probability)
    bad = m - int(keep.sum())
    if bad and (2 * bad >= m or m - bad < min_points):
        return GateResult(keep, float(np.inf), b * (m - bad), "outlier_frame", point_nis)
    if bad:
        idx = rows[keep].ravel()
        nis = frame_nis(y[idx], S[np.ix_(idx, idx)])
    else:                                  # every point kept: the whole frame, as ordered
        nis = frame_nis(y, S)
    dof = b * (m - bad)
    reason = None if nis <= threshold(dof, probability) else "outlier_frame"
    return GateResult(keep, nis, dof, reason, point_nis)


def frame_nis(y, S) -> float:
    """``y^T S^-1 y`` (inf when it cannot be formed)."""
    with np.errstate(over="ignore", invalid="ignore"):
        try:
            value = float(y @ SPDFactor(S).solve(y))
        except (np.linalg.LinAlgError, ValueError):
            return float(np.inf)
    return value if np.isfinite(value) else float(np.inf)
