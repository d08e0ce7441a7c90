"""Which parameters the data determine: a rank test of the accumulated
Jacobian, with a relative threshold — found, not assumed (docs/model.md section 8).

Columns are taken in priority order (the motion/pose states first, then the
link errors in parameter order) and a column is kept if its component
orthogonal to the span of the kept ones is larger than ``threshold`` times
its norm (Gram-Schmidt with re-orthogonalisation, i.e. a QR with a fixed,
meaningful pivot order). A dependent link column is *pinned*. The order
makes the outcome the docs/formats.md gauge: the four base parameters fall into
the span of the pose/motion columns, and of a parallel pair d_i, d_{i+1}
the later one is pinned. Parameters named in ``priority`` (an unknown
mount) are tested right after the motion columns, so that what they absorb
(dtheta_n, dd_n) is the part pinned.

A column whose size depends on how the data were taken (the time offset's,
proportional to the joint velocities) is also tested against its prior
(``informed``): when the data alone would determine it no better than its
prior 1-sigma, it is pinned too. An arm that stands still or barely moves
leaves the offset undetermined, however independent its column's direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..numerics.kernel_cache import loads_kernels

__all__ = ["Identifiability", "fold_rows", "rank_test"]

#: Default relative threshold: a parallel-axis pair with a 0.5 deg twist error
#: leaves a residual ratio near 4e-6 (docs/model.md section 8); well-determined
#: columns stay above 1e-2.
DEFAULT_THRESHOLD = 1e-4


@dataclass(frozen=True)
class Identifiability:
    """Outcome of :func:`rank_test` for the link parameters.

    ``identifiable`` name -> bool; ``ratio`` name -> the column's residual
    fraction (1 = orthogonal to everything before it, 0 = fully dependent);
    ``motion_null`` the motion columns found dependent (gauges of the motion
    model itself, e.g. the rotation centre along the axis).
    """

    identifiable: dict
    ratio: dict
    motion_null: tuple
    threshold: float

    @property
    def pinned(self) -> tuple[str, ...]:
        return tuple(k for k, v in self.identifiable.items() if not v)

    @property
    def weak(self) -> tuple[str, ...]:
        """Pinned parameters not dependent to rounding (``ratio`` above
        ``WEAK``): too weakly determined by these data, which more data of
        the same arm may determine."""
        return tuple(k for k in self.pinned if self.ratio[k] > WEAK)

    @property
    def estimated(self) -> tuple[str, ...]:
        """The parameters a fit with priors keeps in its state: the
        identifiable ones and the :attr:`weak` ones, whose priors hold them.
        Pinned at nominal, a weak parameter's error would be absorbed by the
        parameters it nearly depends on, biasing them far beyond a 1-sigma
        that no longer carries its prior uncertainty; kept, the posterior
        along that direction is its prior. Only the dependencies of the
        model (the gauge) are pinned."""
        weak = set(self.weak)
        return tuple(k for k, v in self.identifiable.items() if v or k in weak)

    def plain(self) -> dict:
        """The outcome as plain values (a checkpoint's record; :meth:`from_plain`)."""
        return {"identifiable": self.identifiable, "ratio": self.ratio,
                "motion_null": list(self.motion_null), "threshold": self.threshold}

    @classmethod
    def from_plain(cls, d: dict) -> Identifiability:
        return cls(d["identifiable"], d["ratio"], tuple(d.get("motion_null", ())), d["threshold"])


#: a pinned column's residual ratio above this is not a dependency of the
#: model (those leave rounding, 1e-15): :attr:`Identifiability.weak`
WEAK = 1e-10

#: a column shorter than this fraction of the longest is zero (rounding left
#: in a column that is zero by the model, which no relative test can tell)
ZERO_COLUMN = 1e-12


@njit(cache=True, error_model="numpy", nogil=True)
def _residual_ratios(J, order, threshold: float, floor: float, prior_std):
    """``(keep, ratio)`` per column of ``J`` taken in ``order``: its residual
    fraction orthogonal to the kept columns before it (0 for a column no
    longer than ``floor``), kept if above ``threshold`` and, where
    ``prior_std`` is positive, if that residual's length times it exceeds 1
    (:func:`rank_test`'s ``informed``). Compiled: a Python loop of small
    numpy calls per column costs many filter steps."""
    rows, cols = J.shape
    basis = np.zeros((cols, rows))                         # the kept directions, a row each
    keep, ratio = np.zeros(cols, dtype=np.bool_), np.zeros(cols)
    kept = 0
    r, c = np.empty(rows), np.empty(cols)
    for k in order:
        norm = np.sqrt(np.sum(J[:, k] ** 2))
        if not norm > floor:
            continue
        r[:] = J[:, k] / norm
        for _ in range(2):                                 # twice is enough (Kahan)
            for b in range(kept):                          # c = basis^T r, then r -= basis c
                c[b] = 0.0
                for i in range(rows):
                    c[b] += basis[b, i] * r[i]
            for b in range(kept):
                for i in range(rows):
                    r[i] -= c[b] * basis[b, i]
        rho = np.sqrt(np.sum(r ** 2))
        ratio[k] = rho
        if rho > threshold and (prior_std[k] <= 0.0 or rho * norm * prior_std[k] > 1.0):
            keep[k] = True
            basis[kept] = r / rho
            kept += 1
    return keep, ratio


@njit(cache=True, error_model="numpy", nogil=True)
def fold_rows(R, B):
    """The triangular factor of ``[R; B]`` for an upper-triangular ``R``
    (n, n) and rows ``B`` (m, n): ``[R; B] = Q R'`` with Q orthonormal, by
    Householder reflections that meet only R's diagonal and B (``B`` is
    overwritten). Folding a stacked Jacobian's rows in a block at a time
    gives its triangular factor (the same up to the rows' signs, which no
    rank test sees: ``R'^T R' = R^T R + B^T B``) without a QR of the whole
    stack."""
    n, m = R.shape[0], B.shape[0]
    out = R.copy()
    v = np.empty(m)
    for j in range(n):
        top = out[j, j]
        sq = top * top
        for i in range(m):
            sq += B[i, j] * B[i, j]
        norm = np.sqrt(sq)
        if norm == 0.0:
            continue
        alpha = -norm if top >= 0.0 else norm
        v0 = top - alpha
        for i in range(m):
            v[i] = B[i, j]
        beta = 1.0 / (alpha * v0)             # 2 / |v|^2, |v|^2 = 2 alpha (alpha - top)
        for c in range(j + 1, n):
            t = v0 * out[j, c]
            for i in range(m):
                t += v[i] * B[i, c]
            t *= beta
            out[j, c] += t * v0
            for i in range(m):
                B[i, c] += t * v[i]
        out[j, j] = alpha
        for i in range(m):
            B[i, j] = 0.0
    return out


def rank_test(J: np.ndarray, motion_names, link_names, threshold: float = DEFAULT_THRESHOLD,
              priority=(), informed=None) -> Identifiability:
    """Rank test of ``J`` (rows: whitened measurements; columns: the motion
    states, then the kinematic parameters ``link_names``); ``priority``:
    names among ``link_names`` tested before the others; ``informed``: name
    -> prior 1-sigma of parameters the data must determine better than
    that (the part of the column orthogonal to every column before it is
    the data's information on it: its norm times the prior 1-sigma must
    exceed 1)."""
    J = np.asarray(J, float)
    m = len(motion_names)
    if J.shape[1] != m + len(link_names):
        raise ValueError(f"J: {J.shape[1]} columns for {m} motion and {len(link_names)} link "
                         "parameters")
    first = [m + link_names.index(n) for n in priority]
    order = list(range(m)) + first + [k for k in range(m, J.shape[1]) if k not in first]
    floor = ZERO_COLUMN * np.linalg.norm(J, axis=0).max(initial=0.0)
    prior_std = np.zeros(J.shape[1])
    for name, std in (informed or {}).items():
        prior_std[m + link_names.index(name)] = std
    keep, rho = _residual_ratios(np.ascontiguousarray(J), np.array(order, dtype=np.int64),
                                 float(threshold), float(floor), prior_std)
    motion_null = [motion_names[k] for k in range(m) if not keep[k]]
    ident = {n: bool(keep[m + i]) for i, n in enumerate(link_names)}
    ratio = {n: float(rho[m + i]) for i, n in enumerate(link_names)}
    return Identifiability(ident, ratio, tuple(motion_null), threshold)


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the rank test's kernel now, not
    in the step that first runs it."""
    _residual_ratios(np.eye(2), np.arange(2), DEFAULT_THRESHOLD, 0.0, np.zeros(2))
    fold_rows(np.zeros((2, 2)), np.zeros((1, 2)))
