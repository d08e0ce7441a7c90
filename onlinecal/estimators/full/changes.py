"""The full-information filter's change test (:mod:`onlinecal.estimators.change`)
on its innovation sequence, and its answer to a jump.

Hypothesis ``(o, j)``: from frame ``o`` of the last ``WINDOW`` frames on,
link parameter ``j`` is ``d`` larger than the filter models. The filter's
estimation error then carries ``Phi_k e_j d`` on top of the no-change error,
with the error response ``Phi`` started at ``I`` before frame ``o`` and
carried by the filter's own error dynamics::

    Phi <- F Phi               (the prediction to the next frame; F = I on
                                the link errors)
    Phi <- (I - K H) Phi       (a frame the filter used; K H = P Hw^T Hw)

so each frame's innovation ``y`` (covariance ``S = H P H^T + sigma^2 I``,
whitened by ``S = L L^T``: ``yw = L^-1 y``, ``Hw = L^-1 H``) is
``Hw Phi e_j d`` plus white noise. The test's sums are those of the fit of
every frame (:mod:`..change`, module doc) with the signature in place of
the regressor: ``G_j = sum Hw Phi e_j . yw``, ``C_j = sum |Hw Phi e_j|^2``;
the share of the jump the estimate of ``j`` has taken up is ``1 -
Phi_jj``. The same rule decides (:func:`..change.best_jump`: Bonferroni
threshold from ``[filter] change_probability``, the jump must explain the
frames and change two of them, the named parameter separated from every
other one; an alarm that does not single one out waits until its onset is
the oldest of a full window).

A frame the gate rejects is evidence too (a knock looks like outliers at
first): its innovation at the predicted state joins the sums, and the
state is the one before the frame, as for any rejected frame (the step is
``held``: the calibrator keeps the test's sums and does not undo it; the
error responses stay at the state's time). Its innovation shares the
state's error with the next frames' (which a used frame's update would
have taken out), a correlation small beside the image noise once the
filter has converged; its terms are added as if independent. A fired test moves the state
by the jump's response and widens its covariance by the jump's 1-sigma
(``x += Phi e_j d``, ``P += Phi e_j e_j^T Phi^T std^2``: the linear
filter's exact answer, the estimation error being orthogonal to the
innovations the jump is estimated from), a rejected frame is then updated
at the moved state, and the sums start again.

The test runs once the early window has closed (its refits replace the
state as a whole) on the link errors and the mount (not the time offset).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ...model.sample import Sample
from ...numerics.kernel_cache import loads_kernels
from ...numerics.rotations import exp_so3
from ...numerics.small_matrices import cholesky_into, mm, substitute
from ..change import WINDOW, best_jump, change_record, hypotheses
from ..contract import StepResult
from .core import MotionEKF

__all__ = ["ChangeEvidence", "FullChanges", "add_frame", "frame_sums", "no_evidence"]


class ChangeEvidence(NamedTuple):
    """The change test's sums over the last frames (oldest onset first):
    ``phi`` (W, dim, k) each onset's error response at the state's time,
    ``G``, ``C`` and ``raw`` (W, k) the sums of :func:`..change.hypotheses`,
    and per frame its whitened ``squares``, ``rows`` and time ``t``.
    Arrays a step rebinds, never writes into."""

    phi: np.ndarray
    G: np.ndarray
    C: np.ndarray
    raw: np.ndarray
    squares: np.ndarray
    rows: np.ndarray
    t: np.ndarray


def no_evidence(dim: int, k: int) -> ChangeEvidence:
    """The sums of no frame, for a state of ``dim`` entries and ``k`` candidates."""
    return ChangeEvidence(np.zeros((0, dim, k)), np.zeros((0, k)), np.zeros((0, k)),
                          np.zeros((0, k)), np.zeros(0), np.zeros(0, dtype=np.int64),
                          np.zeros(0))


def add_frame(ev: ChangeEvidence, frame, slots, used: bool) -> tuple[ChangeEvidence, np.ndarray]:
    """``(evidence, phi)``: ``ev`` with one more frame and its onset, and
    the onsets' error responses after it (module doc). ``frame`` is
    ``(Fm, y, H, P, r2, t)``: the motion block's transition from the
    state's time, the innovation and Jacobian rows at the predicted state,
    its covariance, the noise variance and the frame's time; ``slots`` the
    candidates' entries of the state; ``used``: whether the filter updated
    with the frame (else the responses stay at the state's time, the
    returned ``phi`` being the predicted ones). Raises LinAlgError when the
    innovation's covariance is not positive definite."""
    Fm, y, H, P, r2, t = frame
    tail = slice(ev.t.size - min(ev.t.size, WINDOW - 1), None)     # the onsets kept
    ok, kept, phi, G, C, raw, squares = frame_sums(
        ev.phi[tail], ev.G[tail], ev.C[tail], ev.raw[tail], (Fm, y, H, P, r2), slots, used)
    if not ok:
        raise np.linalg.LinAlgError("the innovation's covariance is not positive definite")
    return ChangeEvidence(kept, G, C, raw, np.append(ev.squares[tail], squares),
                          np.append(ev.rows[tail], y.size), np.append(ev.t[tail], t)), phi


@njit(cache=True, error_model="numpy", nogil=True)
def frame_sums(phi, G, C, raw, frame, slots, used):
    """:func:`add_frame`'s arithmetic, compiled (at these sizes numpy's
    calls would cost many times the ~0.1 M multiply-adds): ``(ok, kept,
    after, G, C, raw, squares)`` from the onsets kept (``phi``, ``G``,
    ``C``, ``raw``) and ``frame = (Fm, y, H, P, r2)``; ``kept`` the
    responses to keep (``after`` if ``used``, else the ones before the
    prediction), ``after`` those after the frame, ``squares`` its whitened
    squares; ``ok`` False when ``S`` is not positive definite."""
    Fm, y, H, P, r2 = frame
    W, dim, k = phi.shape[0] + 1, P.shape[0], slots.size
    d, m = Fm.shape[0], y.size
    old = np.zeros((W, dim, k))
    old[:W - 1] = phi
    for c in range(k):
        old[W - 1, slots[c], c] = 1.0
    X = np.ascontiguousarray(old.transpose(1, 0, 2)).reshape(dim, W * k)   # one product each
    X[:d] = mm(Fm, X[:d])
    PHt = mm(P, np.ascontiguousarray(H.T))
    S = mm(H, PHt)
    for i in range(m):
        S[i, i] += r2
    L = np.zeros((m, m))
    if not cholesky_into(S, L):
        return False, old, old, G, C, raw, 0.0
    white = np.empty((m, dim + 1))
    white[:, :dim] = H
    white[:, dim] = y
    substitute(L, white, False)
    Hw, yw = np.ascontiguousarray(white[:, :dim]), white[:, dim]
    rho = mm(Hw, X)                                     # (m, W k)
    Gn, Cn, rawn = np.zeros((W, k)), np.zeros((W, k)), np.zeros((W, k))
    Gn[:W - 1], Cn[:W - 1], rawn[:W - 1] = G, C, raw
    for c in range(k):
        own = 0.0
        for i in range(m):
            own += Hw[i, slots[c]] ** 2
        for w in range(W):
            rawn[w, c] += own
    for i in range(m):
        for j in range(W * k):
            Gn.flat[j] += rho[i, j] * yw[i]
            Cn.flat[j] += rho[i, j] * rho[i, j]
    if used:
        X -= mm(mm(P, np.ascontiguousarray(Hw.T)), rho)
    after = np.ascontiguousarray(X.reshape(dim, W, k).transpose(1, 0, 2))
    return True, after if used else old, after, Gn, Cn, rawn, float(np.sum(yw * yw))


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel now, with the argument
    types of a real call."""
    k, dim = 2, 5
    ev = no_evidence(dim, k)
    frame = (np.eye(3), np.zeros(4), np.ones((4, dim)), np.eye(dim), 1.0)
    for used in (True, False):
        frame_sums(ev.phi, ev.G, ev.C, ev.raw, frame, np.array([3, 4]), used)


class FullChanges(MotionEKF):
    """The change test and response of :class:`.filter.FullInformationFilter`
    (module doc), on the state of :class:`.core.MotionEKF`."""

    #: the change test's sums (:class:`ChangeEvidence`); None: not started
    _evidence = None

    def _set_active(self, active):
        """:meth:`.core.MotionEKF._set_active`, and the parameters the test
        names a jump in: the kinematic ones in the state that the data
        determine. A weakly determined one, held in the state by its prior
        (``Identifiability.estimated``), moves the predictions so little
        that a jump in it large enough to explain any one bad frame leaves
        the next frames as they are: it would turn a gross outlier into a
        change."""
        super()._set_active(active)
        determined = np.array([self._determined(self.names[i]) for i in self._kinematic_active],
                              dtype=bool)
        self._tested = self._kinematic_active[determined]
        self._tested_slots = self._kinematic_slots[determined]

    def _tests_changes(self) -> bool:
        """Whether this frame runs the change test (module doc)."""
        return (self.cfg.change_probability > 0 and not self._window
                and not self._iterated())

    def _test_change(self, s: Sample, out, before: tuple, prior: tuple) -> StepResult:
        """The frame's outcome ``out`` of :meth:`update` with the change test
        (module doc): ``before`` the state ``(R, x, P, t)`` before the
        prediction, ``prior`` ``(R, x, P, r2)`` after it (``r2`` the noise
        variance the update weighed with)."""
        if isinstance(out, str) and out != "outlier_frame":
            return StepResult(reason=out)
        used = not isinstance(out, str)
        try:
            ev, phi = add_frame(self._evidence_now(), self._frame_terms(s, prior, used),
                                self._tested_slots, used)
        except np.linalg.LinAlgError:
            ev, phi = None, None
        self._evidence = ev
        jump = self._jump(ev)
        if jump is None:
            return self._outcome(out, before)
        v = phi[jump.onset, :, jump.parameter]
        if not used:
            self.R, self.x, self.P = prior[:3]
        self._move(v, jump)
        lag = ev.t.size - jump.onset
        change = change_record(self.names[self._tested[jump.parameter]], jump, lag,
                               float(ev.t[jump.onset]))
        self._evidence = None
        if not used:
            out = self.update(s)
        return self._outcome(out, None)._replace(change=change)

    def _outcome(self, out, before: tuple | None) -> StepResult:
        """The step's result: a used frame counted, a rejected one held with
        the state ``before`` it (None: the state now, moved by a jump)."""
        if isinstance(out, str):
            if before is not None:
                self.R, self.x, self.P, self.t = before
            return StepResult(reason=out, held=True)
        self.frames += 1
        return StepResult.of(out, self.points_dropped)

    def _evidence_now(self) -> ChangeEvidence:
        """The test's sums, empty when there are none for this state."""
        ev, k = self._evidence, self._tested_slots.size
        if ev is None or ev.phi.shape[1:] != (self.dim, k):
            return no_evidence(self.dim, k)
        return ev

    def _frame_terms(self, s: Sample, prior: tuple, used: bool) -> tuple:
        """``(Fm, y, H, P, r2, t)`` of :func:`add_frame`: the rows the update
        used (all of a rejected frame's)."""
        y, H, _ = self._innovation
        if used and self.points_dropped:
            y, H, _, _ = self._measure(prior[0], prior[1], s, self._points_used)
        return self._transition, y, H, prior[2], prior[3], s.t

    def _jump(self, ev: ChangeEvidence | None):
        """The jump the test names on ``ev`` now, or None (module doc)."""
        if ev is None or ev.t.size < 2:
            return None
        h = hypotheses(ev.G, ev.C, ev.raw, 1.0 - np.diagonal(
            ev.phi[:, self._tested_slots], axis1=1, axis2=2), float(ev.squares.sum()),
            int(ev.rows.sum()))
        jump = best_jump(h, self.cfg.change_probability, self.cfg.gate_probability)
        if jump is None or not (jump.separated or (ev.t.size == WINDOW and jump.onset == 0)):
            return None
        return jump

    def _move(self, v: np.ndarray, jump) -> None:
        """The state moved by a jump's response ``v`` (module doc)."""
        x = self.x + v * jump.size
        self.R, x[:3] = exp_so3(x[:3]) @ self.R, 0.0
        self.x = x
        self.P = np.ascontiguousarray(self.P + np.outer(v, v) * jump.std ** 2)
        self._fix_axis_gauge()

    def change_state(self) -> dict | None:
        """The test's sums for a checkpoint (plain arrays), None if none."""
        return None if self._evidence is None else self._evidence._asdict()

    def load_change_state(self, st: dict | None) -> None:
        """Inverse of :meth:`change_state`."""
        self._evidence = None if st is None else ChangeEvidence(**st)
