"""The image noise estimated from the data (``[cameras] pixel_sigma =
"auto"``): one variance component, the variance of a pixel coordinate,
from the post-fit residuals of everything the full-information filter has
fitted (docs/model.md section 10, "Unknown image noise").

For a linear(ised) least-squares problem with weights ``1 / sigma^2`` the
residuals ``v`` after the fit have ``E[v^T v] = sigma_true^2 r`` when
``sigma = sigma_true``, with the redundancy ``r = m - tr(J C J^T)``: the
``m`` coordinates less the parameters' share of them (``C`` the
posterior covariance over whitened Jacobian rows ``J``; priors take part
of the share). ``sigma^2 = sum v^T v / sum r`` is the variance-component
estimate (Helmert; Foerstner 1979): its fixed point is the true noise.

Before the first fit there is no estimate, and the per-frame pose tests
run at a generous start (``AUTO_SIGMA``), which lets through corners a
pixel off that the fit then cannot explain at the noise it finds. So
when the first fit begins, the buffered frames' pose-test residuals give
a robust start (:func:`robust_sigma`: their median absolute value, which
a few outliers do not move) and the frames are tested again at it.

Its sums come from two places:

- the early window's MAP fit (:mod:`.window_fit`): residuals after its
  last step, ``tr(J C J^T) = sum(C * J^T J)`` from its normal matrix; the
  sums restart at each fit's, which covers every frame so far;
- each Kalman update after it: ``v = innov - H K innov = sigma^2 S^-1
  innov``, ``r = m - tr(H K)`` (the same quantities of the update seen as
  a least-squares fit of the prior and the frame), added to the sums.

Both cost a few products of arrays the update or the fit already holds.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["fit_component", "robust_sigma", "sigma_of", "update_component"]


def fit_component(residuals, sigma: float, A, cov) -> tuple[float, float]:
    """``(squares, redundancy)`` of a MAP fit: ``residuals`` its whitened
    data residuals after its last step (one array per frame), ``sigma`` the
    noise they are whitened by, ``A`` the whitened data normal matrix
    ``J^T J`` and ``cov`` the fit's posterior covariance."""
    squares = sigma ** 2 * float(sum(r @ r for r in residuals))
    rows = sum(r.size for r in residuals)
    return squares, rows - float(np.sum(cov * A))


def update_component(innov, H, K, K_innov) -> tuple[float, float]:
    """``(squares, redundancy)`` of one Kalman update: innovation
    ``innov``, Jacobian ``H``, gain ``K`` and the state step ``K innov``."""
    v = innov - H @ K_innov
    return float(v @ v), innov.size - float(np.einsum("ij,ji->", H, K))


def sigma_of(sums: tuple[float, float]) -> float | None:
    """The estimate ``sqrt(squares / redundancy)`` of the sums, or None
    while they determine none (no redundancy, or no residual)."""
    squares, redundancy = sums
    if not (redundancy > 0 and squares > 0 and math.isfinite(squares / redundancy)):
        return None
    return math.sqrt(squares / redundancy)


def robust_sigma(residuals, parameters: int) -> float | None:
    """The noise of the residuals (one array per frame, each frame fitted
    with ``parameters`` of its own) that a minority of outliers does not
    move: 1.4826 median absolute residual (the Gaussian's sigma), times
    ``sqrt(m / (m - parameters x frames))`` for what the fits absorbed.
    None without redundancy or residual."""
    r = np.abs(np.concatenate(residuals)) if len(residuals) else np.zeros(0)
    redundancy = r.size - parameters * len(residuals)
    if redundancy <= 0:
        return None
    sigma = 1.4826 * float(np.median(r)) * math.sqrt(r.size / redundancy)
    return sigma if sigma > 0 and math.isfinite(sigma) else None
