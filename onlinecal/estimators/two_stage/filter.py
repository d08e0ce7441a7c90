"""Kay's (1995) two-stage online calibrator, ``[filter] estimator = "two_stage"``.

Stage 1 ("rotation", :mod:`.rotation_stage`): an EKF on eq. (33) for the
per-interval rotation k and the theta/alpha errors, from the first
``identify_after`` frames on (buffered for its rank test, then replayed);
it also carries the theta/alpha errors eq. (33) is blind to but eq. (38)
may determine (a parallel pair's split, :mod:`.identifiability`).
Stage 2 ("translation", :mod:`.translation_stage`): from sample
``stage_switch`` (1-based) on, eq. (38) for the a/d errors, the rotation
centre and the translation polynomial, evaluated at stage 1's current k
and theta/alpha; at the switch it replays the frames since the first (its
reference), that work spread over the steps after it
(:mod:`.switch`; stage 1 and the new frames wait meanwhile, then
catch up in order).

From the switch on the two stages are one EKF over both states
(:mod:`.joint`): eq. (38)'s gain corrects stage 1's k and theta/alpha too,
where Kay's stage 2 takes them as exact. Stage 1's error is common to
every eq. (38), and on an arm whose rotations determine theta/alpha poorly
the a/d solution moves far from linearly with it, so no covariance
propagated from fixed stage-1 values is honest there (docs/accuracy.md).

Both stages' measurement noise is the reconstruction covariance of each
frame (eq. (28)) under the image-noise model
(:class:`onlinecal.model.noise.NoiseModel`, through the workspace).

Hot path: once both stages run, a frame is its reconstruction
and one compiled call (:func:`_both_stages`: stage 1's step, the joint
covariance following it, stage 2's step); the motion estimate, which needs
another kinematics pass, is made only when read
(:meth:`TwoStageFilter.deferred_motion_point`). A step assigns new arrays
and never writes into the ones it holds, so a
snapshot may keep references, and :meth:`TwoStageFilter.state` is a few
arrays (the calibrator's restart copies, checkpoints).

The compiled steps here and in :mod:`.rotation_stage` /
:mod:`.translation_stage` carry copies of the kernels they call from
:mod:`onlinecal.estimators.two_stage.kernels`, :mod:`..ekf_kernels` and
:mod:`.joint`; :mod:`onlinecal.numerics.kernel_cache` stamps each cached kernel
with the sources of every module its module imports, so an edit of those
files recompiles them and nothing else.
"""

from __future__ import annotations

from functools import partial
from itertools import pairwise

import numpy as np
from numba import njit

from ...errors import ConfigError
from ...model.config import FilterConfig
from ...model.dynamics import MotionLayout, MotionPoint
from ...model.noise import NoiseModel
from ...model.parameters import ParameterSet
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.kernel_cache import announce_compile, load_kernels
from ...numerics.rotations import exp_so3
from ...numerics.small_matrices import mv, spd_inverse
from .. import identifiability
from ..contract import StepResult
from ..identifiability import Identifiability
from ..work_units import ROTATION_UNITS, STAGE_START_UNITS
from . import rotation_stage, translation_stage
from .equations import Frame, intervals
from .identifiability import BASE_GAUGE, combine, rotation_rank, untested
from .joint import (
    add2,
    condition_on_zero,
    follow1,
    innovation2,
    joint_covariance,
    nis2,
    update2,
)
from .kernels import mean_rate, normalise_quaternion, rotvec
from .records import filter_state, load_filter_state
from .rotation_stage import RotationStage, with_angle_errors
from .switch import SwitchReplay, advance_switch, begin_switch, rank_equation
from .translation_stage import TranslationStage
from .workspace import TwoStageWorkspace

__all__ = ["SwitchReplay", "TwoStageFilter", "initial_step"]


def initial_step(setup: Setup, frames, attitudes) -> np.ndarray:
    """k from the averaged relative rotations of the frames (sign-free, never
    the -omega minimum): ``Exp(mean rotvec(R_j+1 R_j^T) / m_j)``, from their
    ``attitudes`` (:func:`.equations.attitude`)."""
    return mean_rate(np.array([a.qm for a in attitudes]),
                     np.array([float(intervals(setup, fa.t, fb.t))
                               for fa, fb in pairwise(frames)]))


@njit(cache=True, error_model="numpy", nogil=True)
def _translate(Pj, x2, x_lin, x1, par, cols1, slots1, n_slot, args):
    """Stage 2's predict and eq. (38) (:func:`.translation_stage.equation_kernel`,
    ``args`` its own arguments, the cross-stage Jacobian at stage-2 state
    ``x_lin``) at stage 1's state ``x1`` (its theta/alpha ``cols1`` at
    ``slots1``; with ``n_slot >= 0`` its ``n_new`` there is this frame's
    rotation error), then the joint update of both states
    (:func:`.joint.update2`) and k back to unit norm. Returns ``(x1, x2,
    Pj, nis)``, the NIS in the joint innovation covariance (dof 3)."""
    n_hat = x1[n_slot:n_slot + 3] if n_slot >= 0 else np.zeros(3)
    q2, h, H22, R, H21 = translation_stage.equation_kernel(
        x2, x_lin, with_angle_errors(par, cols1, x1), x1[:4], n_hat, n_slot, cols1, slots1,
        x1.size, *args)
    Pj = add2(Pj, q2)
    HP, S = innovation2(Pj, H21, H22, R)
    SI = spd_inverse(S)
    K, Pj = update2(Pj, HP, SI)
    x, Pj, _ = normalise_quaternion(np.concatenate((x1, x2)) - mv(K, h), Pj)
    d1 = x1.size
    return x[:d1], x[d1:], Pj, nis2(SI, h)


@njit(cache=True, error_model="numpy", nogil=True)
def _both_stages(Pj, x2, slots1, args1, args2):
    """One frame once both stages run: stage 1's step
    (:func:`.rotation_stage.step_kernel`, ``args1``), the joint covariance
    and stage 2's estimate following it (:func:`.joint.follow1`: the
    joint gain K2 moves stage 2 along the correlation), then
    :func:`_translate` on the same frame (``args2``). Returns ``(x1, P1,
    x2, P2, x, Pj, nis, attitude)``, ``P1``/``P2`` the blocks of ``Pj``,
    ``x`` the two states stacked (:meth:`TwoStageFilter._stack`), the NIS
    summed over both updates (dof 6) and the frame's attitude at the
    updated errors (the next step's previous one,
    :func:`.rotation_stage.prev_attitude`)."""
    x1, P1, nis1, A1, H1, R1, K1, SI, y, T1 = rotation_stage.step_kernel(*args1)
    Pj, K2 = follow1(Pj, args1[2], A1, H1, K1, SI, R1, T1, P1)
    cols1 = args1[7]
    x2 = x2 + mv(K2, y)
    x1, x2, Pj, nis = _translate(Pj, x2, x2, x1, args1[5], cols1, slots1, 7 + cols1.size, args2)
    att = rotation_stage.prev_attitude(x1, args1[5], args1[6], cols1, args2[4], args2[5])
    d1 = x1.size
    return (x1, np.ascontiguousarray(Pj[:d1, :d1]), x2, np.ascontiguousarray(Pj[d1:, d1:]),
            np.concatenate((x1, x2)), Pj, nis1 + nis, att)



def _warm_up(setup: Setup, cfg: FilterConfig, ws: TwoStageWorkspace):
    """Load (or compile) every kernel a step calls now, not in a control
    loop's frames where a stage starts (~0.1 s each): one step of each
    kind on synthetic frames, through the stages' own argument builders
    (so with the types of real steps). The outcome is discarded."""
    n, tau = setup.robot.n, setup.sample_interval
    P = ws.points.shape[0]
    ws.frame(Sample(0.0, np.zeros(n), np.full((P, 2), np.nan), np.full((P, 2), np.nan)))
    pose = np.eye(4)
    pose[:3, 3] = ws.centroid + 1.0
    f0, f1, f2 = (Frame(j * tau, np.full(n, 0.1 * j), pose, np.eye(6)) for j in range(3))
    cols = np.arange(2 * n)
    r = RotationStage(setup, cfg, np.array([0.0, 0.0, 0.0, 1.0]), cols, ws)
    r.first(f0)
    with np.errstate(all="ignore"):
        try:
            r.step(f1)
            atts = [ws.attitude(f, np.zeros(4 * n)) for f in (f0, f1, f2)]
            initial_step(setup, [f0, f1, f2], atts)
            rotation_rank(setup, [f0, f1, f2], atts, r.k, cfg.identifiability_threshold)
            s = TranslationStage.start(setup, cfg, ws, cols, f0, atts[0], r.k)
            slots = np.arange(r.u.start, r.u.stop)
            J, att = joint_covariance(r.P, s.P), r.attitude_of_prev()
            rank_equation(ws, s, r, slots, r.k, f1)
            _translate(J, s.x, s.x, r.x, ws.parameters, r.cols, slots, r.n_new.start,
                       s.arguments(f1))
            _both_stages(J, s.x, slots, r.arguments(f2, att), s.arguments(f2))
        except np.linalg.LinAlgError:         # synthetic numbers: only the loading counts
            pass


def _motion_point(ws: TwoStageWorkspace, layout: MotionLayout, f: Frame, errors, x1, n_new,
                  s: TranslationStage | None, x2) -> MotionPoint:
    """:meth:`TwoStageFilter.motion_point` of frame ``f``, the link
    ``errors`` (4n), stage 1's state ``x1`` (its rotation error ``n_new``)
    and stage 2 ``s`` at state ``x2``."""
    RT = ws.attitude(f, errors).T
    T = RT @ f.H
    R = exp_so3(-RT[:3, :3] @ x1[n_new]) @ T[:3, :3]
    x = np.zeros(layout.dim)
    x[layout.p] = T[:3, 3]
    if layout.rotating:
        x[layout.omega] = rotvec(x1[:4]) / ws.tau
        centre = T[:3, 3]
        if s is not None:
            centre = s.centre(x2, f.t)
            for i, b in enumerate(s.polynomial(x2), start=1):
                x[layout.b(i)] = b
        x[layout.u] = T[:3, 3] - centre
    return MotionPoint(f.t, R, x)


class TwoStageFilter:
    """The two-stage calibrator behind ``oc.Calibrator`` (module doc).

    ``stage``: ``initialising`` while buffering, ``rotation``, then
    ``translation``. The base gauge (``BASE_GAUGE``) is reported pinned from
    the first frame. Until stage 2 has run its rank test, the other a/d
    errors are reported identifiable and not estimated yet, at their prior
    (error 0, the prior's std; :meth:`not_estimated`). ``noise`` is the
    image-noise model (the calibrator's).
    """

    #: the lists a step appends to; everything else a step rebinds, never
    #: writes into (module doc; :mod:`onlinecal.estimators.contract`)
    lists_in_place = ("_frames", "_queue", "_attitudes")

    def __init__(self, factor, setup: Setup, cfg: FilterConfig, noise: NoiseModel):
        if setup.motion_model == "constant_precession":
            raise ConfigError("[filter] estimator = \"two_stage\": Kay's equations (29)-(38) "
                              "assume a constant rotation; use estimator = \"full\" for "
                              "constant_precession")
        self.setup, self.cfg, self.factor = setup, cfg, factor
        self.layout = MotionLayout(setup.motion_model, setup.translation_degree)
        self.noise = noise
        self.ws = TwoStageWorkspace(setup, self.noise)
        self.names = setup.robot.parameter_names
        self.rotation: RotationStage | None = None
        self.translation: TranslationStage | None = None
        self.joint: np.ndarray | None = None  # the joint covariance (.joint), from the switch
        self.identifiability: Identifiability = untested(self.names, cfg.identifiability_threshold)
        self.stage = "initialising"
        self.count = 0
        self._frames: list[Frame] = []        # buffered for the rank tests and stage 2's replay
        self._queue: list[Frame] = []         # frames waiting while the switch's work runs
        #: the last buffered frames stage 1 has still to take after its start
        #: (:meth:`_catch_up`)
        self._behind = 0
        #: the buffered frames' attitudes at nominal, each made as its frame
        #: arrives (stage 1's start reads them all)
        self._attitudes: list = []
        self._nominal = np.zeros(len(self.names))
        self._switch: SwitchReplay | None = None     # that work, spread over steps
        self._last: Frame | None = None
        self._ident1 = self._ident2 = None     # the stages' rank tests (Identifiability)
        self._carried: tuple = ()             # theta/alpha stage 1 carries for stage 2's test
        self.k0 = None                        # stage 1's prior centre (k from the first frames)
        self._params = self._state = np.zeros(0, int)   # estimated link errors -> state slots
        n = setup.robot.n
        ad = np.array([i for i in range(2 * n, 4 * n) if self.names[i] not in BASE_GAUGE])
        self._pending = (ad, ParameterSet(setup.robot).prior_std(cfg)[ad])
        self._none_pending = (np.arange(0), np.zeros(0))
        self.x: np.ndarray | None = None      # the stacked stage states, None before stage 1 runs
        self._prev_attitude = None            # (qm, A, Du) of stage 1's previous frame (stage 2)
        with announce_compile("two-stage estimator", "about 1.5 min"):
            _warm_up(setup, cfg, self.ws)
            load_kernels(identifiability)

    # -- what Calibrator reads ---------------------------------------------

    @property
    def dim(self) -> int:
        return 0 if self.x is None else self.x.size

    @property
    def P(self) -> np.ndarray | None:
        """The honest covariance of the stacked state (None before stage 1 runs)."""
        if self.rotation is None:
            return None
        return self.rotation.P if self.joint is None else self.joint

    #: equations per frame once both stages run: eq. (33) (3) and eq. (38) (3)
    meas_dim = 6

    @property
    def state_names(self) -> tuple:
        """A name per entry of ``x``: the link errors by name, the other
        stage states as ``rotation_j`` / ``translation_j``."""
        names = [f"rotation_{j}" for j in range(self.rotation.dim)] if self.rotation else []
        if self.translation is not None:
            names += [f"translation_{j}" for j in range(self.translation.dim)]
        for i, j in self._slots().items():
            names[j] = self.names[i]
        return tuple(names)

    def _slots(self) -> dict:
        """Parameter index -> slot in the stacked state, for every estimated link error."""
        return dict(zip(self._params.tolist(), self._state.tolist()))

    def _index_slots(self):
        """Index arrays of :meth:`_slots` (set when a stage starts)."""
        n2 = 2 * self.setup.robot.n
        r, s = self.rotation, self.translation
        params, state = [r.cols], [r.u.start + np.arange(r.cols.size)]
        if s is not None:
            params.append(n2 + s.cols)
            state.append(r.dim + np.arange(s.cols.size))
        self._params, self._state = np.concatenate(params), np.concatenate(state)

    def _stack(self):
        """``x`` after a step: the stage states stacked."""
        r, s = self.rotation, self.translation
        self.x = r.x if s is None else np.concatenate([r.x, s.x])

    def link_errors(self) -> np.ndarray:
        e = np.zeros(len(self.names))
        if self.rotation is not None:
            e[self._params] = self.x[self._state]
        return e

    def link_slots(self) -> tuple[np.ndarray, np.ndarray]:
        """``(parameters, slots)``: the estimated link errors (indices into
        parameter_names) and their slots in ``x`` (:meth:`_slots`); arrays a
        step rebinds, never changes."""
        return self._params, self._state

    def not_estimated(self) -> tuple[np.ndarray, np.ndarray]:
        """The a/d errors but a0 and d1 (the base gauge) until stage 2 runs
        (its rank test and replays done; reported at their prior,
        ``[filter.initial_std]`` ``a``/``d``), then none
        (:meth:`..contract.Estimator.not_estimated`)."""
        return self._pending if self.translation is None else self._none_pending

    def link_covariance(self, indices) -> np.ndarray:
        """Covariance of link parameters (indices into parameter_names),
        cross-stage included; a/d not estimated yet at their prior variance,
        uncorrelated with the rest (:meth:`not_estimated`)."""
        slots = self._slots()
        prior = dict(zip(*(a.tolist() for a in self.not_estimated())))
        at = [k for k, i in enumerate(indices) if i in slots]
        j = [slots[indices[k]] for k in at]
        C = np.zeros((len(indices),) * 2)
        C[np.ix_(at, at)] = self.P[np.ix_(j, j)]
        for k, i in enumerate(indices):
            if i in prior:
                C[k, k] = prior[i] ** 2
        return C

    def deferred_motion_point(self, errors) -> partial:
        """:meth:`motion_point` to be made later (a kinematics pass the hot
        path skips unless the motion is read): a function of this step's
        arrays, which later steps do not write into; ``errors`` is
        :meth:`link_errors` of this step (the caller has it)."""
        s = self.translation
        return partial(_motion_point, self.ws, self.layout, self._last, errors,
                       self.rotation.x, self.rotation.n_new, s, None if s is None else s.x)

    def motion_point(self) -> MotionPoint:
        """The motion now in MotionLayout's convention: the latest measured
        attitude corrected by stage 1's estimate of its reconstruction error,
        omega from k; before stage 2 the centre is unknown and reported at
        the object (u = 0, b = 0)."""
        return self.deferred_motion_point(self.link_errors())()

    # -- the filter ----------------------------------------------------------

    def step(self, sample: Sample) -> StepResult:
        """One validated frame (:meth:`_consume`); nothing here drops points
        or removes earlier frames; deferred while the switch's work is
        under way (the estimate is stage 1's at the switch) or while stage 1
        takes the frames buffered before its start (its estimate is of the
        frames it has taken)."""
        return StepResult.of(self._consume(sample),
                             deferred=self._switch is not None or self._behind > 0)

    def _consume(self, sample: Sample):
        """Consume one frame: ``(nis, dof)`` of the updates this step made,
        None while buffering, or the reconstruction's rejection reason.
        While the switch's work is spread over steps (:func:`.switch.advance_switch`)
        a frame waits in ``_queue`` and stage 1 waits with it, so the switch
        computes what it would in one step, only later."""
        frame = self.ws.frame(sample)
        if isinstance(frame, str):
            return frame
        self.count += 1
        if self._switch is not None:
            self._queue.append(frame)
            out = advance_switch(self, 0.0, 0)
        elif self.translation is not None:
            self._last = frame
            return self._both(frame), 6
        else:
            self._last = frame
            window = self.cfg.identification_frames(self.setup.motion_model)
            switch = max(self.cfg.stage_switch, window)
            self._frames.append(frame)
            if self.rotation is None:
                self._attitudes.append(self.ws.attitude(frame, self._nominal))
                if self.count < window:
                    return None
                self._start_rotation()
                nis = self._catch_up(STAGE_START_UNITS)
            else:
                self._behind += 1
                nis = self._catch_up(0)
            out = None if nis is None else (nis, 3)
            if nis is not None and self.count >= switch:
                out = begin_switch(self, nis)
        self._stack()
        return out

    def _both(self, frame: Frame) -> float:
        """One frame through both stages (:func:`_both_stages`, which also
        stacks ``x``); its NIS."""
        r, s = self.rotation, self.translation
        r.x, r.P, s.x, s.P, self.x, self.joint, nis, self._prev_attitude = _both_stages(
            self.joint, s.x, self._slots1, r.arguments(frame, self._prev_attitude),
            s.arguments(frame))
        r.prev, s.t = frame, frame.t
        return nis

    def _translate(self, x1, s: TranslationStage, joint, frame: Frame, current: bool, x_lin):
        """One eq. (38) update of the replay's stage-1 state ``x1`` and stage
        2 ``s`` (:func:`_translate`, cross-stage Jacobian at ``x_lin``) with
        joint covariance ``joint``; ``current``: the frame is stage 1's
        current one (its rotation error is stage 1's ``n_new``). Returns
        ``(x1, joint, nis)``."""
        r = self.rotation
        n_slot = r.n_new.start if current else -1
        x1, s.x, joint, nis = _translate(joint, s.x, s.x if x_lin is None else x_lin, x1,
                                         self.ws.parameters, r.cols, self._slots1, n_slot,
                                         s.arguments(frame))
        s.t = frame.t
        return x1, joint, nis

    def _start_rotation(self):
        """Stage 1's rank test on the buffered frames (at nominal, k from the
        averaged relative rotations), then its EKF at its prior on the
        first; the others it takes in this and the next steps
        (:meth:`_catch_up`)."""
        frames, atts = self._frames, self._attitudes
        self.k0 = initial_step(self.setup, frames, atts)
        self._ident1, self._carried = rotation_rank(self.setup, frames, atts, self.k0,
                                                    self.cfg.identifiability_threshold)
        self._attitudes = []
        self.identifiability = combine(self.names, self._ident1, None, self._carried)
        self._begin_rotation()
        self.rotation.first(frames[0])
        self._behind = len(frames) - 1
        self.stage = "rotation"

    def _catch_up(self, spent: int) -> float | None:
        """Stage 1 through the buffered frames it has still to take, oldest
        first, as many as ``[filter] step_budget`` less ``spent`` units
        have room for (``ROTATION_UNITS`` a frame, one frame at least): its
        NIS of the current frame once it has taken it, else None."""
        take = max((self.cfg.step_budget - spent) // ROTATION_UNITS, 1)
        first = len(self._frames) - self._behind
        frames = self._frames[first:first + take]
        for f in frames:
            nis = self.rotation.step(f)
        self._behind -= len(frames)
        return None if self._behind else nis

    def _begin_rotation(self):
        """Stage 1 at its prior, on the columns stage 1's rank test kept and
        those it carries for stage 2 (:mod:`.identifiability`), less those
        stage 2's test has pinned."""
        ident = combine(self.names, self._ident1, self._ident2, self._carried).identifiable
        cols = [i for i, nm in enumerate(self.names[:2 * self.setup.robot.n]) if ident[nm]]
        self.rotation = RotationStage(self.setup, self.cfg, self.k0, cols, self.ws)
        self._slots1 = np.arange(self.rotation.u.start, self.rotation.u.stop)
        self._index_slots()

    def _pin(self, slots):
        """Stage 1 at the switch conditioned on its carried errors at
        ``slots`` being zero (stage 2's test pinned them), without them
        (:meth:`_begin_rotation` leaves them out now); k back to unit norm
        (the condition moves it in its tangent, which changes the norm to
        second order)."""
        r = self.rotation
        x, P = condition_on_zero(r.x, r.P, slots)
        x[:4] /= np.linalg.norm(x[:4])
        keep = np.setdiff1d(np.arange(x.size), slots)
        prev = r.prev
        self._begin_rotation()
        r = self.rotation
        r.x, r.P, r.prev = x[keep], np.ascontiguousarray(P[np.ix_(keep, keep)]), prev

    # -- checkpoint (onlinecal.checkpoint) and the calibrator's restart copies

    def state(self) -> dict:
        """Everything ``step`` depends on: arrays and plain values (no objects;
        :func:`.records.filter_state`)."""
        return filter_state(self)

    def load_state(self, st: dict) -> None:
        """Inverse of :meth:`state` on a filter built from the same setup and config."""
        load_filter_state(self, st)
