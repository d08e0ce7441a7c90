"""The two-stage filter's stage switch (:mod:`.filter`), as work spread over steps.

At sample ``stage_switch`` stage 2 starts: its rank test on the frames
buffered since the first (its reference), then two replays of them from
its prior (docs/model.md section 7), then the frames that arrived
meanwhile, in order. ``[filter] step_budget`` bounds the work of a step;
:class:`SwitchReplay` is the work under way between steps (a value in the
filter's checkpoint). The functions here advance a
:class:`~.filter.TwoStageFilter`'s switch: they read and rebind its stage
states and buffers, and use its own steps (``_both``, ``_translate``,
``_pin``, ``_index_slots``); stage 1 waits, untouched, until the second
replay ends.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..contract import evolved
from ..work_units import BOTH_UNITS, PHASE_UNITS, REPLAY_UNITS, ROW_UNITS
from .equations import Frame
from .identifiability import combine, translation_rank, translation_rows
from .joint import joint_covariance
from .rotation_stage import RotationStage
from .translation_stage import TranslationStage, equation_kernel
from .workspace import TwoStageWorkspace

if TYPE_CHECKING:
    from .filter import TwoStageFilter

__all__ = ["SwitchReplay", "advance_switch", "begin_switch", "rank_equation"]


@dataclass(frozen=True, eq=False)
class SwitchReplay:
    """The stage switch's work under way (:func:`advance_switch`):
    the frames it covers (``end``: the first ``end`` buffered ones, the
    switch frame last), its ``phase`` (``rank``, ``replay``, then
    ``queue``: the frames that waited), the frames ``done`` in it; the rank
    test's ``rows`` so far; the stage-2 ``stage`` record
    (:meth:`.translation_stage.TranslationStage.state`), stage 1's state
    ``x1`` (eq. (38) updates it too; each pass starts from stage 1 at the
    switch, which waits meanwhile) and the ``joint`` covariance of the
    replay, and its linearisation point ``x_lin`` (None in the first
    pass). A value: a step makes a new one."""

    end: int
    stage: dict
    phase: str = "rank"
    done: int = 0
    rows: tuple = ()
    joint: np.ndarray | None = None
    x_lin: np.ndarray | None = None
    x1: np.ndarray | None = None

    def state(self) -> dict:
        """Plain values and arrays (a checkpoint's)."""
        st = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        st["rows"] = list(self.rows)
        return st

    @classmethod
    def from_state(cls, st: dict) -> SwitchReplay:
        return cls(**{**st, "rows": tuple(st["rows"])})


def rank_equation(ws: TwoStageWorkspace, s: TranslationStage, r: RotationStage, slots1, k,
                  frame: Frame):
    """``(H, R, H21)``: eq. (38) of ``frame`` over stage 2 ``s``'s state (at
    its prior, every a/d column) and over stage 1 ``r``'s (its theta/alpha
    at ``slots1``), at nominal theta/alpha and ``k``: stage 2's rank rows
    (:func:`_rank_rows`)."""
    return equation_kernel(s.x, s.x, ws.parameters, k, np.zeros(3), -1, r.cols, slots1, r.dim,
                           *s.arguments(frame))[2:5]


def begin_switch(f: TwoStageFilter, nis):
    """At the switch (stage 1 of filter ``f`` has taken the current frame):
    stage 2's rank test on the frames so far against the first, then its
    EKF over them, as work spread over steps (:class:`SwitchReplay`,
    :func:`advance_switch`). Returns this step's ``(nis, dof)`` (stage
    1's, and whatever of stage 2 this step finished), or None."""
    r, n2 = f.rotation, 2 * f.setup.robot.n
    every = np.arange(n2)
    rank = TranslationStage.start(f.setup, f.cfg, f.ws, every, f._frames[0],
                                  f.ws.attitude(f._frames[0], np.zeros(2 * n2)), r.k)
    f._switch = SwitchReplay(len(f._frames), rank.state())
    return advance_switch(f, 0.0 if nis is None else nis, 0 if nis is None else 3, PHASE_UNITS)


def advance_switch(f: TwoStageFilter, nis: float, dof: int, spent: int = 0):
    """The switch's work of this step of filter ``f``, ``[filter]
    step_budget`` units (``ROW_UNITS`` ...) less the ``spent`` ones, in
    order: stage 2's rank rows of the frames since the first, two replays
    of them (docs/model.md section 7), then the frames that waited
    (``f._both``). Every step does at least one frame or phase end.
    Returns ``(nis, dof)`` of this step's updates, ``nis``/``dof`` given
    included (None if none)."""
    budget = f.cfg.step_budget - spent
    while budget > 0 and f._switch is not None:
        job = f._switch
        if job.phase == "rank":             # a rank or replay piece is the step's work
            f._switch = _rank_rows(f, job, budget)
            break
        if job.phase == "replay":
            f._switch, (n, d) = _replay(f, job, budget)
            nis, dof = nis + n, dof + d
            break
        frame = f._queue.pop(0)
        f._last = frame
        nis, dof = nis + f._both(frame), dof + 6
        budget -= BOTH_UNITS
        f._switch = job if f._queue else None
    return (nis, dof) if dof else None


def _rank_rows(f: TwoStageFilter, job: SwitchReplay, budget: int) -> SwitchReplay:
    """Stage 2's rank test (at nominal and stage 1's k at the switch, as
    :func:`.identifiability.translation_identifiability`), its rows from
    the compiled stage-2 step over every a/d column, the frames
    ``budget`` units have room for (one at least); after the last frame
    the test, and the replay's start (in a step with its units left, or
    in the next). Returns the job."""
    n2, r = 2 * f.setup.robot.n, f.rotation
    stage = TranslationStage.from_state(f.setup, f.cfg, f.ws, job.stage)
    rows = list(job.rows)
    take = max(budget // ROW_UNITS, 1)
    cols = list(r.cols)
    carried = [r.u.start + cols.index(f.names.index(nm)) for nm in f._carried]
    for frame in f._frames[1 + job.done:min(job.end, 1 + job.done + take)]:
        H, R, H21 = rank_equation(f.ws, stage, r, f._slots1, r.k, frame)
        rows.append(translation_rows(H, R, n2, H21[:, carried]))
    done = len(rows)
    budget -= ROW_UNITS * (done - job.done)
    if 1 + done < job.end or (budget < PHASE_UNITS and done > job.done):
        return evolved(job, done=done, rows=tuple(rows))
    f._ident2 = ident = translation_rank(f.setup, rows, f.cfg.identifiability_threshold,
                                         f._carried)
    pinned = [j for j, nm in zip(carried, f._carried) if not ident.identifiable[nm]]
    if pinned:
        f._pin(pinned)
    cols = np.array([i for i, nm in enumerate(f.names[n2:]) if ident.identifiable[nm]],
                    dtype=np.int64)
    return _replay_pass(f, job, cols, None)


def _replay_pass(f: TwoStageFilter, job: SwitchReplay, cols, x_lin) -> SwitchReplay:
    """A replay of the frames since the first from stage 2's prior and
    stage 1 at the switch (which waits, untouched, until the replay
    ends)."""
    ref, r = f._frames[0], f.rotation
    e = np.zeros(len(f.names))
    e[:2 * f.setup.robot.n] = r.angle_errors()
    s = TranslationStage.start(f.setup, f.cfg, f.ws, cols, ref, f.ws.attitude(ref, e), r.k)
    return evolved(job, phase="replay", done=0, rows=(), stage=s.state(),
                   joint=joint_covariance(r.P, s.P), x_lin=x_lin, x1=r.x)


def _replay(f: TwoStageFilter, job: SwitchReplay, budget: int):
    """Replay the frames ``budget`` units have room for (one at least); a
    pass's end in a step with its units left, or in the next. The
    replay runs twice from the same prior. The first pass finds the
    least-squares solution of the
    frames' eq. (38) at stage 1's estimate; the second takes the
    cross-stage Jacobians there. Their lever arms depend on the stage-2
    state, which the first updates move far from the prior: taken at
    those a-priori states, the joint covariance misstates how the a/d
    errors follow k and theta/alpha (docs/accuracy.md gives the resulting
    NEES, with its command). At the end of the second pass stage 2 runs
    (its NIS of the switch frame returned) and the waiting frames follow.
    Returns the job and ``(nis, dof)`` of the updates that count."""
    s = TranslationStage.from_state(f.setup, f.cfg, f.ws, job.stage)
    x1, joint, nis, last = job.x1, job.joint, 0.0, job.end - 1
    take = max(budget // REPLAY_UNITS, 1)
    frames = range(1 + job.done, min(job.end, 1 + job.done + take))
    for j in frames:
        x1, joint, nis = f._translate(x1, s, joint, f._frames[j], j == last, job.x_lin)
    done = job.done + len(frames)
    budget -= REPLAY_UNITS * len(frames)
    if 1 + done < job.end or (job.x_lin is None and budget < PHASE_UNITS and frames):
        return evolved(job, done=done, stage=s.state(), joint=joint, x1=x1), (0.0, 0)
    if job.x_lin is None:
        return _replay_pass(f, job, s.cols, s.x.copy()), (0.0, 0)
    r, d1 = f.rotation, x1.size
    r.x, r.P = x1, np.ascontiguousarray(joint[:d1, :d1])
    s.P = np.ascontiguousarray(joint[d1:, d1:])
    f.translation, f.joint, f._prev_attitude = s, joint, r.attitude_of_prev()
    f.identifiability = combine(f.names, f._ident1, f._ident2, f._carried)
    f._index_slots()
    f._frames, f.stage = [], "translation"
    job = evolved(job, phase="queue") if f._queue else None
    return job, (nis, 3)
