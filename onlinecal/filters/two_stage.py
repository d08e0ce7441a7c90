"""Kay's (1995) two-stage online calibrator, ``[filter] estimator = "two_stage"``.

Stage 1 ("rotation", :mod:`.rotation_stage`): an EKF on eq. (33) for the
per-interval rotation k and the theta/alpha errors, from the first
``identify_after`` frames on (buffered for its rank test, then replayed).
Stage 2 ("translation", :mod:`.translation_stage`): from sample
``stage_switch`` (1-based) on, an EKF on eq. (38) for the a/d errors, the
rotation centre and the translation polynomial, evaluated at stage 1's
current k and theta/alpha; at the switch it replays the frames since the
first (its reference). Stage 1 keeps running and never sees eq. (38).

Stage 1's errors are common to every eq. (38), so the reported covariance
is the joint one of :class:`.consider.JointCovariance` (cross-stage terms
included), not stage 2's own least-squares covariance.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..batch import MotionPoint
from ..config import FilterConfig
from ..dynamics import MotionLayout
from ..errors import ConfigError
from ..identifiability import Identifiability
from ..rotations import exp_so3
from ..sample import Sample
from ..setup import Setup
from ..two_stage_kernels import rotvec
from ..two_stage_model import Frame, attitude, intervals, lmat
from ..two_stage_workspace import TwoStageWorkspace
from .consider import JointCovariance
from .rotation_stage import RotationStage
from .translation_stage import TranslationStage
from .two_stage_identifiability import (
    combine,
    rotation_identifiability,
    translation_identifiability,
)

__all__ = ["TwoStageFilter", "initial_step"]


def initial_step(setup: Setup, frames, errors) -> np.ndarray:
    """k from the averaged relative rotations of the frames (sign-free, never
    the -omega minimum): ``Exp(mean rotvec(R_j+1 R_j^T) / m_j)``."""
    att = [attitude(setup, f, errors).qm for f in frames]
    rel = [Rotation.from_quat(lmat(b) @ (a * [-1, -1, -1, 1])).as_rotvec()
           / intervals(setup, fa.t, fb.t)
           for a, b, fa, fb in zip(att, att[1:], frames, frames[1:])]
    return Rotation.from_rotvec(np.mean(rel, axis=0)).as_quat()


class TwoStageFilter:
    """The two-stage calibrator behind ``oc.Calibrator`` (module doc).

    ``stage``: ``initialising`` while buffering, ``rotation``, then
    ``translation``. Until stage 2 has run its rank test, the a/d errors are
    reported not identifiable (not estimated: error 0, no std).
    """

    def __init__(self, setup: Setup, cfg: FilterConfig):
        if setup.motion_model == "constant_precession":
            raise ConfigError("[filter] estimator = \"two_stage\": Kay's equations (29)-(38) "
                              "assume a constant rotation; use estimator = \"full\" for "
                              "constant_precession")
        self.setup, self.cfg = setup, cfg
        self.layout = MotionLayout(setup.motion_model, setup.translation_degree)
        self.ws = TwoStageWorkspace(setup)
        self.names = setup.robot.parameter_names
        self.rotation: RotationStage | None = None
        self.translation: TranslationStage | None = None
        self.joint: JointCovariance | None = None
        self.identifiability: Identifiability | None = None
        self.stage = "initialising"
        self.count = 0
        self._frames: list[Frame] = []        # buffered for the rank tests and stage 2's replay
        self._last: Frame | None = None
        self._ident1: Identifiability | None = None
        self.k0 = None                        # stage 1's prior centre (k from the first frames)
        self._cols1: list[int] = []
        self._params = self._state = np.zeros(0, int)   # estimated link errors -> state slots

    # -- what Calibrator reads ---------------------------------------------

    @property
    def dim(self) -> int:
        return sum(s.dim for s in (self.rotation, self.translation) if s is not None)

    @property
    def x(self):
        """The stacked stage states, None before stage 1 runs."""
        if self.rotation is None:
            return None
        return np.concatenate([s.ekf.x for s in (self.rotation, self.translation) if s])

    @property
    def P(self) -> np.ndarray | None:
        """The honest covariance of the stacked state (None before stage 1 runs)."""
        if self.rotation is None:
            return None
        return self.joint.P if self.joint else self.rotation.ekf.P

    #: equations per frame once both stages run: eq. (33) (3) and eq. (38) (3)
    meas_dim = 6
    #: no outlier gate here: nothing dropped, no window frames removed later
    points_dropped = late_rejected = 0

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

    def link_errors(self) -> np.ndarray:
        e = np.zeros(len(self.names))
        if self.rotation is not None:
            e[self._params] = self.x[self._state]
        return e

    def link_std(self) -> np.ndarray:
        s = np.full(len(self.names), np.nan)
        if self.rotation is not None:
            s[self._params] = np.sqrt(np.diag(self.P)[self._state])
        return s

    def link_covariance(self, indices) -> np.ndarray:
        """Covariance of link parameters (indices into parameter_names), cross-stage included."""
        slots = self._slots()
        j = [slots[i] for i in indices]
        return self.P[np.ix_(j, j)].copy()

    def motion_point(self) -> MotionPoint:
        """The motion now in MotionLayout's convention: the latest measured
        attitude corrected by stage 1's estimate of its reconstruction error,
        omega from k; before stage 2 the centre is unknown and reported at
        the object (u = 0, b = 0)."""
        L, f, r = self.layout, self._last, self.rotation
        RT = self.ws.attitude(f, self.link_errors()).T
        T = RT @ f.H
        R = exp_so3(-RT[:3, :3] @ r.ekf.x[r.n_new]) @ T[:3, :3]
        x = np.zeros(L.dim)
        x[L.p] = T[:3, 3]
        if L.rotating:
            x[L.omega] = rotvec(r.k) / self.setup.sample_interval
            centre = T[:3, 3]
            s = self.translation
            if s is not None:
                centre = s.centre(f.t)
                for i, b in enumerate(s.polynomial(), start=1):
                    x[L.b(i)] = b
            x[L.u] = T[:3, 3] - centre
        return MotionPoint(f.t, R, x)

    # -- the filter ----------------------------------------------------------

    def _errors(self) -> np.ndarray:
        """theta/alpha from stage 1, a/d at nominal: what every attitude and
        eq. (38) is evaluated at (eq. (38) is exactly linear in a/d)."""
        e = np.zeros(len(self.names))
        e[:2 * self.setup.robot.n] = self.rotation.angle_errors()
        return e

    def step(self, sample: Sample):
        """Consume one frame: ``(nis, dof)`` of its updates, None while
        buffering, or the reconstruction's rejection reason."""
        frame = self.ws.frame(sample)
        if isinstance(frame, str):
            return frame
        self.count += 1
        self._last = frame
        window = self.cfg.identification_frames(self.setup.motion_model)
        switch = max(self.cfg.stage_switch, window)
        if self.translation is None:
            self._frames.append(frame)
        if self.rotation is None:
            if self.count < window:
                return None
            self._start_rotation()
            return None if self.count < switch else self._start_translation()
        nis = self._rotate(frame)
        if self.translation is not None:
            return nis + self._translate(frame), 6
        if self.count >= switch:
            return nis + self._start_translation()[0], 6
        return nis, 3

    def _rotate(self, frame: Frame) -> float:
        """One stage-1 step, with the joint covariance and stage 2 following."""
        r, J = self.rotation, self.joint
        nis = r.step(frame, self._errors())
        if J:
            self.translation.ekf.x += J.follow1(r.last, r.ekf.P) @ r.last.y
        return nis

    def _translate(self, frame: Frame) -> float:
        """One stage-2 step; returns its NIS in the honest innovation covariance."""
        s, r, J = self.translation, self.rotation, self.joint
        J.add2(s.predict(frame.t))
        current = frame is r.prev                 # stage 1 holds its rotation error as n_new
        h, H, R, H21 = s.equation(frame, self._errors(), r.k, r.cols, self._slots1, r.dim,
                                  r.ekf.x[r.n_new] if current else None,
                                  r.n_new.start if current else -1)
        nis = J.nis2(H21, H, R, h)
        s.update(h, H, R)
        J.update2(H21, H, s.ekf.K, R)
        return nis

    def _start_rotation(self):
        """Stage 1's rank test on the buffered frames (at nominal, k from the
        averaged relative rotations), then its EKF over them."""
        frames = self._frames
        self.k0 = initial_step(self.setup, frames, np.zeros(len(self.names)))
        self._ident1 = rotation_identifiability(self.setup, frames, self.k0,
                                                self.cfg.identifiability_threshold)
        self._cols1 = [i for i, nm in enumerate(self.names[:2 * self.setup.robot.n])
                       if self._ident1.identifiable[nm]]
        self.identifiability = combine(self.names, self._ident1, None)
        self.rotation = RotationStage(self.setup, self.cfg, self.k0, self._cols1, self.ws)
        self._slots1 = np.arange(self.rotation.u.start, self.rotation.u.stop)
        self._index_slots()
        self.rotation.first(frames[0])
        for f in frames[1:]:
            self.rotation.step(f, self._errors())
        self.stage = "rotation"

    def _start_translation(self):
        """Stage 2's rank test on the frames so far against the first, then its
        EKF over them; returns ``(nis, 3)`` of the current frame's update."""
        ref, frames, r = self._frames[0], self._frames[1:], self.rotation
        e = self._errors()
        ident = translation_identifiability(self.setup, ref, frames, r.k,
                                            self.cfg.identifiability_threshold)
        cols = [i for i, nm in enumerate(self.names[2 * self.setup.robot.n:])
                if ident.identifiable[nm]]
        self.translation = TranslationStage(self.setup, self.cfg, ref,
                                            attitude(self.setup, ref, e), r.k, cols, self.ws)
        self.joint = JointCovariance(r.ekf.P, self.translation.ekf.P)
        self._index_slots()
        self.identifiability = combine(self.names, self._ident1, ident)
        self._frames = []
        self.stage = "translation"
        nis = None
        for f in frames:
            nis = self._translate(f)
        return nis, 3
