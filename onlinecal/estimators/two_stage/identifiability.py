"""Which link errors each of Kay's stages can determine, found from the
data by :func:`onlinecal.estimators.identifiability.rank_test` (docs/model.md section 8) —
the same implementation as the full-information filter's.

Each stage stacks its whitened equations over the frames seen so far, the
motion columns first: stage 1 eq. (33) over k's tangent (3) and the 2n
theta/alpha errors; stage 2 eq. (38) over rho, b and e_r, then the 2n a/d
errors. Outcome on every arm: theta1/alpha0 (stage 1) and a0/d1 (stage 2)
are the base gauge; a parallel pair (alpha_i = 0) leaves theta_{i+1} in
stage 1 (identical orientation columns) and d_{i+1} in stage 2.

Stage 1's test cannot tell a gauge from a blind spot of eq. (33): the
base gauge's columns lie in k's, but theta_{i+1} of a parallel pair only
repeats theta_i's column, and eq. (38) separates the two (the pair's
split moves the centroid through a_i). Stage 1 therefore carries the
theta/alpha errors its test pins that the motion columns alone do not
explain (:func:`rotation_rank`'s ``carried``: at their prior, which eq.
(33) leaves along the blind spot), and stage 2's test decides them
(:func:`translation_rank`'s ``carried``), tested before the a/d errors.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from ...model.setup import Setup
from ..identifiability import Identifiability, rank_test
from .equations import (
    TranslationLayout,
    attitude,
    gmat,
    intervals,
    qmul,
    rotation_equation,
    step_rotation,
    translation_equation,
)
from .kernels import rotation_rank_rows
from .translation_stage import axis_basis

__all__ = ["BASE_GAUGE", "combine", "rotation_identifiability", "rotation_rank",
           "translation_identifiability", "translation_rank", "translation_rows", "untested"]

#: the base transform's four errors: the object's unknown pose absorbs them
#: on every arm, so no data determine them (stage 1's test pins theta1 and
#: alpha0, stage 2's a0 and d1)
BASE_GAUGE = ("theta1", "alpha0", "a0", "d1")


#: stage 1's motion columns in its rank rows (k's tangent)
MOTION1 = ("k_x", "k_y", "k_z")


def _whiten(H, R) -> np.ndarray:
    return np.linalg.solve(np.linalg.cholesky(R), H)


def rotation_identifiability(setup: Setup, frames, atts, k0, threshold) -> Identifiability:
    """Stage 1's rank test at nominal (``atts``: the frames' attitudes there,
    :func:`.equations.attitude`), evaluated at the model's predicted
    attitudes: at the measured ones the link-error misfit would leave
    theta1/alpha0 slightly independent (they are a gauge only where
    ``q(k+1) = K q(k)`` holds)."""
    n = setup.robot.n
    zero = np.zeros(3)
    rows = []
    for (a, pa), (b, att_b) in pairwise(zip(frames, atts)):
        m = intervals(setup, a.t, b.t)
        pb = att_b.predicted(qmul(step_rotation(k0, m)[0], pa.qm))
        _, Hk, Hu, Hp, Hn, qc = rotation_equation(k0, m, pa, pb, zero, zero, np.arange(2 * n))
        Sn = Hn @ b.C[:3, :3] @ Hn.T
        S = Hp @ a.C[:3, :3] @ Hp.T + Sn + np.trace(Sn) / 3 * np.outer(qc, qc)
        rows.append(_whiten(np.hstack([Hk @ gmat(k0), Hu]), S))
    return _rotation_rank(setup, rows, threshold)


def rotation_rank(setup: Setup, frames, atts, k0,
                  threshold) -> tuple[Identifiability, tuple[str, ...]]:
    """:func:`rotation_identifiability` with each pair's rows from one
    compiled kernel (:func:`.kernels.rotation_rank_rows`): what stage 1's
    start runs. Also returns the pinned theta/alpha errors stage 1 carries
    for stage 2 to decide (module doc): those the test keeps against k's
    columns alone."""
    rows = [rotation_rank_rows(k0, float(intervals(setup, a.t, b.t)), pa.qm, pa.A, pa.Du,
                               att_b.RT, att_b.J, np.ascontiguousarray(a.C[:3, :3]),
                               np.ascontiguousarray(b.C[:3, :3]))
            for (a, pa), (b, att_b) in pairwise(zip(frames, atts))]
    ident = _rotation_rank(setup, rows, threshold)
    names = setup.robot.parameter_names[:2 * setup.robot.n]
    pinned = [j for j, nm in enumerate(names) if not ident.identifiable[nm]]
    alone = rank_test(np.vstack(rows)[:, [0, 1, 2, *(3 + j for j in pinned)]], MOTION1,
                      [names[j] for j in pinned], threshold)
    return ident, tuple(nm for nm, ok in alone.identifiable.items() if ok)


def _rotation_rank(setup: Setup, rows, threshold) -> Identifiability:
    """The rank test of stage 1's stacked rows."""
    return rank_test(np.vstack(rows), MOTION1, setup.robot.parameter_names[:2 * setup.robot.n],
                     threshold)


def translation_names(degree: int) -> tuple[str, ...]:
    """Names of stage 2's motion states."""
    return (("rho_1", "rho_2") + tuple(f"b{i}_{c}" for i in range(1, degree + 1) for c in "xyz")
            + ("e_ref_x", "e_ref_y", "e_ref_z"))


def translation_identifiability(setup: Setup, ref, frames, k, threshold) -> Identifiability:
    """Stage 2's rank test over ``frames`` against the reference frame, at
    nominal (as stage 1's and the full-information filter's: a parallel pair
    is a structural dependence, which an estimated twist error of 0.5 deg
    would only blur to a ratio near 1e-2) and stage 1's ``k``."""
    n, m = setup.robot.n, setup.translation_degree
    e = np.zeros(4 * n)
    layout = TranslationLayout(axis_basis(k), np.arange(2 * n))
    att_ref = attitude(setup, ref, e)
    s0 = np.zeros(2 * n + 2 + 3 * m + 3)
    rows = []
    for f in frames:
        _, H, R, _ = translation_equation(setup, f, ref, attitude(setup, f, e), att_ref, k, layout,
                                          s0)
        rows.append(translation_rows(H, R, 2 * n))
    return translation_rank(setup, rows, threshold)


def translation_rows(H, R, n_ad: int, H_carried=None) -> np.ndarray:
    """A frame's whitened eq. (38) rows for the rank test, motion columns
    first: ``H`` over ``[a/d errors (n_ad), rho, b, e_r]``, ``R`` its noise;
    ``H_carried`` its columns of the theta/alpha errors stage 1 carries
    (module doc), after the a/d ones."""
    extra = [] if H_carried is None else [H_carried]
    return _whiten(np.hstack([H[:, n_ad:], H[:, :n_ad], *extra]), R)


def translation_rank(setup: Setup, rows, threshold, carried=()) -> Identifiability:
    """The rank test of the stacked :func:`translation_rows`, over the a/d
    errors and the ``carried`` theta/alpha errors (their columns last,
    tested first: a parallel pair's split before the a/d errors its
    centroid shift resembles)."""
    n, m = setup.robot.n, setup.translation_degree
    return rank_test(np.vstack(rows), translation_names(m),
                     list(setup.robot.parameter_names[2 * n:]) + list(carried), threshold,
                     priority=tuple(carried))


def untested(names, threshold: float) -> Identifiability:
    """The outcome before either stage's test: the base gauge
    (``BASE_GAUGE``) pinned, every other parameter identifiable (ratio
    NaN)."""
    return Identifiability({nm: nm not in BASE_GAUGE for nm in names},
                           dict.fromkeys(names, float("nan")), (), threshold)


def combine(names, first: Identifiability, second: Identifiability | None,
            carried=()) -> Identifiability:
    """One Identifiability over all 4n names: stage 1's theta/alpha, stage 2's
    a/d and the ``carried`` theta/alpha (identifiable, ratio NaN, until
    stage 2 has tested them: the data identify them; stage 2 only has not
    estimated them yet; a0 and d1, the base gauge, pinned meanwhile)."""
    ident, ratio = dict(first.identifiable), dict(first.ratio)
    null = tuple(first.motion_null)
    rest = [nm for nm in names if nm not in ident or nm in carried]
    for nm in rest:
        ident[nm] = bool(second.identifiable[nm]) if second else nm not in BASE_GAUGE
        ratio[nm] = second.ratio[nm] if second else float("nan")
    if second:
        null += tuple(second.motion_null)
    return Identifiability({k: ident[k] for k in names}, {k: ratio[k] for k in names}, null,
                           first.threshold)
