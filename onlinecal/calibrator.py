"""``oc.Calibrator``: frame validation, the chosen estimator, and the
:class:`onlinecal.Estimate` a user reads (docs/formats.md)."""

from __future__ import annotations

import copy
import math
from collections import Counter
from functools import partial
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import SetupError
from .estimate import Snapshot
from .estimators.contract import StepResult
from .estimators.health import HealthMonitor
from .estimators.planning import ready, suggest
from .estimators.registry import build_estimator
from .factors import factor_for
from .factors.base import numbers
from .model.config import Config, FilterConfig
from .model.devices import DeviceSetup, Measurement
from .model.dynamics import MotionLayout
from .model.noise import NoiseModel
from .model.sample import Sample
from .model.setup import Setup

__all__ = ["REJECTION_REASONS", "Calibrator"]

#: Why a frame was not used. ``non_finite``: NaN/inf time or joint angle, an
#: infinite image coordinate (NaN marks a point not seen), or an update whose
#: arithmetic overflowed; ``bad_shape``: not a Sample of numbers of the
#: setup's shapes; ``too_few_points``: fewer than 3 points seen in both
#: cameras (pixel cameras: in any camera); ``behind_camera``: the estimator
#: predicts a seen point at depth <= 0 (a measured point alone cannot be behind a camera; see
#: ``onlinecal.estimators.frame_check``); ``time_order``: t not after the last
#: used frame's; ``outlier_frame``: the chi-square gate threw the frame out.
REJECTION_REASONS = ("non_finite", "bad_shape", "too_few_points", "behind_camera",
                     "time_order", "outlier_frame")

#: numpy floating-point faults that reject a frame rather than corrupt the state
_FP_FAULTS = dict(over="raise", invalid="raise", divide="raise")
#: frames whose log index a change's time is looked up among (Calibrator._changed)
INDEXED = 64


class _Outcome(NamedTuple):
    """What became of one frame, as its snapshot reports it (the fields of
    :class:`onlinecal.Estimate` of the same names)."""

    t: float
    accepted: bool
    reason: str | None
    nis: float | None
    nis_dof: int | None
    points_rejected: int = 0
    health: str = "ok"
    deferred: bool = False
    change: dict | None = None


def _time_of(sample) -> float:
    """A frame's time stamp for its Estimate (NaN when it has none usable)."""
    try:
        t = numbers(sample.t, ())
    except Exception:                      # see factors.base.numbers
        return float("nan")
    return float("nan") if t is None else float(t)


# The undo record, the snapshots and the restart point below rely on the
# estimators' contract (:mod:`onlinecal.estimators.contract`): a step
# rebinds its arrays and grows only the lists in ``lists_in_place``.
# tests/test_embedding.py checks both (test_freeze_copies_every_list_a_step_grows,
# test_healthy_copy_is_not_changed_by_later_steps).


def freeze(estimator) -> dict:
    """What undoes one step of ``estimator``: its attributes, the lists it
    appends to copied (the contract above). Per step far cheaper than
    ``checkpoint()``, which serialises the same."""
    state = vars(estimator).copy()
    for k in estimator.lists_in_place:
        state[k] = state[k].copy()
    return state


def _shared(a: np.ndarray) -> np.ndarray:
    """``a`` for a snapshot: a read-only view (no later step writes into it)."""
    v = a.view()
    v.setflags(write=False)
    return v


def thaw(estimator, state: dict) -> None:
    vars(estimator).clear()
    vars(estimator).update(state)


def healthy_copy(estimator) -> dict:
    """What to restart ``estimator`` from: its checkpoint state
    (``state()``: a few arrays, where a copy of the object would copy its
    workspace and compiled scratch too). Not copied: no later step writes into its arrays (the
    contract above), and ``state()`` makes its containers new."""
    return estimator.state()


def restart(estimator, healthy: dict):
    """The estimator continuing from ``healthy`` (:func:`healthy_copy`)."""
    estimator.load_state(copy.deepcopy(healthy))
    return estimator


def motion_dict(setup: Setup, layout: MotionLayout, R, x, t) -> dict:
    """The motion estimate in docs/formats.md's keys, from a state at time t."""
    R0, x0, _ = layout.propagate(R, x, t, -t)
    p0 = x0[layout.p]
    out = {"orientation0": Rotation.from_matrix(R0).as_quat().tolist(), "position0": p0.tolist()}
    if not layout.rotating:
        out.update(omega=[0.0, 0.0, 0.0], centre0=p0.tolist(), translation=[])
        return out
    w = x0[layout.omega]
    c0 = p0 - x0[layout.u]
    centroid = R0 @ setup.object_points.mean(axis=0) + p0
    if w @ w > 0:
        c0 = c0 + w * (w @ (centroid - c0)) / (w @ w)
    out.update(omega=w.tolist(), centre0=c0.tolist(),
               translation=[x0[layout.b(i)].tolist() for i in range(1, layout.degree + 1)])
    if layout.precessing:
        out["omega_body"] = x0[layout.omega_body].tolist()
    return out


def _deferred_motion_dict(setup: Setup, layout: MotionLayout, point) -> dict:
    """:func:`motion_dict` of the motion point ``point()`` makes."""
    p = point()
    return motion_dict(setup, layout, p.R, p.x, p.t)


def _by_name(names, values) -> dict:
    """name -> value, None where the value is not finite (a pinned sigma)."""
    return {k: (v if math.isfinite(v) else None) for k, v in zip(names, values.tolist())}


def _std_by_name(names, covariance, parameters, slots, pending) -> dict:
    """:func:`_by_name` of the 1-sigmas in ``covariance`` (None: nothing
    estimated yet) of parameters ``parameters`` (indices into ``names``) at
    state ``slots``, and of those not estimated yet, ``pending`` (indices,
    prior 1-sigmas); None for the others."""
    sd = np.full(len(names), np.nan)
    if covariance is not None:
        sd[parameters] = np.sqrt(covariance.diagonal()[slots])
    sd[pending[0]] = pending[1]
    return _by_name(names, sd)


class Calibrator:
    """Online calibrator: ``step(sample) -> Estimate``, once per stereo frame.

    ``setup`` is the nominal world (:func:`onlinecal.load_setup`), ``cfg`` a
    :class:`onlinecal.Config` (or its ``filter`` section; None: defaults).
    A bad frame is rejected with a reason and counted; it never raises.

    Embedding: ``step`` does only the filter's work and returns a
    :class:`onlinecal.estimate.Snapshot` (an ``Estimate`` with the state
    behind it), built completely and then published by one reference swap,
    so ``latest()`` from another thread never sees a half-made one and no
    lock is held; ``checkpoint()``/``restore()`` continue bit-identically.
    """

    def __init__(self, setup: Setup | DeviceSetup, cfg: Config | FilterConfig | None = None):
        fc = cfg.filter if isinstance(cfg, Config) else (cfg or FilterConfig())
        if isinstance(setup, Setup) and setup.mounted:
            raise SetupError(f"object.on = {setup.object_on!r}: such a target is calibrated as "
                             "a pose device from its board poses; write its log with "
                             "onlinecal track (onlinecal.io.pose_log), then calibrate that log")
        self.setup, self.cfg = setup, fc
        #: the sensor's measurement model (:mod:`onlinecal.factors`)
        self.factor = factor_for(setup, fc)
        self.factor.check_config(fc)
        #: the estimated parameters: link errors (then the mount, if unknown;
        #: for a device, both of its poses)
        self.params = self.factor.parameters(fc)
        self._filter = build_estimator(self.factor, setup, fc)
        self.rejected = Counter()
        self.used = 0
        self.points_rejected = 0
        self.recoveries = 0
        #: every change the estimator detected (``Estimate.change``), in order
        self.changes: list[dict] = []
        self._indices: list[tuple] = []   # (t, log index) of the last frames the filter took
        self.health = HealthMonitor(fc.health_window, 1 - (1 - fc.gate_probability) ** 2)
        self._healthy = self._candidate = None      # filter copies (see _watch)
        self._since_copy = 0
        self.nis_sum = 0.0
        self.nis_dof_sum = 0
        self._last_t = None
        self._latest: Snapshot | None = None
        self._names = self.params.names
        self._gauge = None          # (identifiability, identifiable dict, state names)

    @property
    def noise(self) -> NoiseModel | None:
        """The image-noise model every part of the estimator weighs, gates and
        bounds with now (:mod:`onlinecal.model.noise`): the setup's, or with
        ``pixel_sigma = "auto"`` the estimator's estimate so far; None for a
        device, whose noise its setup states or its estimator estimates."""
        return self._filter.noise

    @property
    def state_dim(self) -> int:
        return self._filter.dim

    @property
    def meas_dim(self) -> int:
        """Measurement dimension of a full frame: every point in every camera
        (``full``); eq. (33)'s 3 plus eq. (38)'s 3 (``two_stage``)."""
        return self._filter.meas_dim

    def step(self, sample: Sample | Measurement) -> Snapshot:
        """Consume one frame and return the current estimate. Never raises
        for a bad frame: it is rejected with a reason, counted, and the
        estimator's state is left exactly as it was."""
        reason, clean = self.factor.validate(sample, self._last_t)
        change = None
        if reason is None:
            self._indices = (self._indices + [(clean.t, self._seen())])[-INDEXED:]
            f = self._filter
            before = freeze(f)
            try:
                with np.errstate(**_FP_FAULTS):
                    res = f.step(clean)
            except (FloatingPointError, np.linalg.LinAlgError):
                res = StepResult(reason="non_finite")
            if res.reason is not None and not res.held:
                thaw(f, before)
            reason = res.reason
            change = self._changed(res.change)
            self._count_late(res.late_rejected, res.late_accepted)
        if reason is not None:
            self.rejected[reason] += 1
            if reason == "outlier_frame":
                self.health.add(None, None, gated=True)
            t, nis, dof, dropped = _time_of(sample), None, None, 0
            deferred = self._latest is not None and self._latest.deferred
        else:
            self.used += 1
            self._last_t = t = clean.t
            nis, dof = res.nis, res.dof
            if nis is not None:
                self.nis_sum += nis
                self.nis_dof_sum += dof
            self.health.add(nis, dof)
            dropped, deferred = res.points_dropped, res.deferred
            self.points_rejected += dropped
        health = "changed" if reason is None and change is not None else \
            self._watch(reason is None)
        return self._publish(_Outcome(t, reason is None, reason, nis, dof, dropped, health,
                                      deferred, change))

    def _seen(self) -> int:
        """Frames stepped so far: the log index of the frame being stepped."""
        return self.used + sum(self.rejected.values())

    def _changed(self, change: dict | None) -> dict | None:
        """``Estimate.change`` of an estimator's change record (its frame the
        log index of the first changed frame: found by its time among the
        last ``INDEXED`` frames, else counted back over the frames the
        estimator holds), kept in ``changes``; the health window restarts,
        its innovations being of the arm before."""
        if change is None:
            return None
        change = dict(change)
        lag = change.pop("lag")
        change["frame"] = next((i for t, i in reversed(self._indices) if t == change["t"]),
                               self._seen() - lag + 1)
        self.changes.append(change)
        self.health.reset()
        return change

    def _count_late(self, rejected: int, accepted: int = 0) -> None:
        """Frames the estimator removed after using them (``rejected``), and
        frames it used after rejecting them (``accepted``)."""
        if rejected or accepted:
            self.rejected["outlier_frame"] += rejected - accepted
            self.used += accepted - rejected

    def _watch(self, accepted: bool) -> str:
        """Divergence watch (:mod:`onlinecal.estimators.health`). While healthy, a copy of
        the estimator is taken every window; it becomes the restart point
        once a further healthy window confirms it. With ``recover``, an
        inconsistent filter is replaced by that copy. Returns the state."""
        state = self.health.state
        if state == "ok":
            if accepted and self.health.full and self._filter.x is not None:
                self._since_copy += 1
                if self._since_copy >= self.health.window:
                    self._healthy, self._candidate = self._candidate, healthy_copy(self._filter)
                    self._since_copy = 0
        elif self.cfg.recover and self._healthy is not None:
            self._filter = restart(self._filter, self._healthy)
            self.health.reset()
            self._candidate, self._since_copy = None, 0
            self.recoveries += 1
            self._gauge = None
        return state

    def _gauge_views(self):
        """The identifiable dict and state names, rebuilt only when the gauge changes."""
        f = self._filter
        g = self._gauge
        if g is None or g[0] is not f.identifiability or g[1] != f.dim:
            pinned = set(f.identifiability.pinned) if f.identifiability else set()
            ident = {n: n not in pinned for n in self._names}
            self._gauge = g = (f.identifiability, f.dim, ident, f.state_names)
        return g[2], g[3]

    def _publish(self, outcome: _Outcome) -> Snapshot:
        """Build the immutable snapshot of the state now and of the frame's
        ``outcome``, and swap it in."""
        f = self._filter
        e = f.link_errors()
        covariance = None if f.P is None else _shared(f.P)
        ident, state_names = self._gauge_views()
        pending = f.not_estimated()
        motion = None
        if f.x is not None and f.layout is not None:
            motion = partial(_deferred_motion_dict, self.setup, f.layout,
                             f.deferred_motion_point(e))
        snap = Snapshot.complete(
            t=outcome.t, stage=f.stage, link_errors=partial(_by_name, self._names, e),
            link_std=partial(_std_by_name, self._names, covariance, *f.link_slots(), pending),
            not_estimated=tuple(self._names[i] for i in pending[0]) if pending[0].size else (),
            identifiable=partial(dict, ident),
            motion=motion, accepted=outcome.accepted, reason=outcome.reason,
            nis=outcome.nis, nis_dof=outcome.nis_dof, frames_used=self.used,
            points_rejected=outcome.points_rejected, health=outcome.health,
            deferred=outcome.deferred, change=outcome.change,
            time_offset=f.time_offset() if self.cfg.estimate_time_offset else None,
            errors=_shared(e),
            covariance=covariance, state_names=state_names,
            parameters=self.params)
        self._latest = snap
        return snap

    def latest(self) -> Snapshot | None:
        """The most recent snapshot (immutable; safe to read from any thread)."""
        return self._latest

    def motion_point(self):
        """The motion state now (:class:`onlinecal.estimators.batch.MotionPoint`), or None."""
        f = self._filter
        return None if f.x is None or f.layout is None else f.motion_point()

    @property
    def filter(self):
        """The estimator behind this calibrator (to read; stepping it
        directly bypasses the frame checks and the undo of a bad frame)."""
        return self._filter

    @property
    def process_noise(self) -> dict | None:
        """The ``[filter.process_noise]`` ``"auto"`` rates fitted so far by
        group (variance per second); None when no rate is fitted."""
        fitted = getattr(self._filter, "fitted_process_noise", None)
        return None if fitted is None else fitted()

    @property
    def estimator(self) -> str:
        return self.cfg.estimator

    def link_covariance(self, names) -> np.ndarray:
        """The filter's covariance of the named parameters (those not
        estimated yet at their prior, ``Estimate.not_estimated``)."""
        return self._filter.link_covariance([self._names.index(n) for n in names])

    def suggest(self, candidates, k: int = 1, travel_weight: float = 0.0, *, limits=None,
                current=None, criterion: str = "information"):
        """The k next-best of ``candidates`` (K, n) joint configurations given
        every frame so far: an :class:`onlinecal.estimators.planning.Suggestion`
        (``indices``, ``gain`` nats, ``predicted_std``, ``feasible``).
        ``limits`` ``(lower, upper)`` joint bounds; ``travel_weight`` per
        radian from ``current`` and between picks; ``criterion``
        "information" (the expected information gain) or "trace" (the
        expected reduction of the parameters' variances normalised by their
        priors). Device setups from the first frame, camera setups (the
        full estimator) from their third frame (:meth:`can_suggest`); never
        changes the calibrator (:mod:`onlinecal.estimators.planning`)."""
        return suggest(self._filter, candidates, k, travel_weight, limits=limits,
                       current=current, criterion=criterion)

    def can_suggest(self) -> bool:
        """Whether :meth:`suggest` can plan now (a camera setup's full
        estimator needs three frames first; the two-stage one never plans)."""
        return ready(self._filter)

    def corrected_robot(self):
        """The nominal robot with the current estimates (links, mount) applied."""
        return self.params.model(self._filter.link_errors())

    def state(self) -> dict:
        """Everything that continues this calibrator bit-identically, as
        plain containers and arrays: ``calibrator`` (its counters, health
        window, last time stamp and the latest snapshot's fields) and
        ``filter`` (the estimator's ``state()``). :meth:`checkpoint`
        serialises it; :meth:`load_state` applies it."""
        last = self._latest
        return {
            "calibrator": {
                "rejected": dict(self.rejected), "used": self.used, "nis_sum": self.nis_sum,
                "nis_dof_sum": self.nis_dof_sum, "last_t": self._last_t,
                "points_rejected": self.points_rejected, "recoveries": self.recoveries,
                "changes": [dict(c) for c in self.changes],
                "indices": [list(ti) for ti in self._indices],
                "health": [None if h is None else list(h) for h in self.health.frames],
                "latest": None if last is None else {
                    "t": last.t, "accepted": last.accepted, "reason": last.reason,
                    "nis": last.nis, "nis_dof": last.nis_dof,
                    "points_rejected": last.points_rejected, "health": last.health,
                    "deferred": last.deferred, "change": last.change}},
            "filter": self._filter.state(),
        }

    def load_state(self, state: dict) -> None:
        """Continue from :meth:`state`'s record (of a calibrator with this
        setup and config, freshly made); republishes its latest snapshot."""
        self._filter.load_state(state["filter"])
        c = state["calibrator"]
        self.rejected.update(c["rejected"])
        self.used, self.nis_sum, self.nis_dof_sum = c["used"], c["nis_sum"], c["nis_dof_sum"]
        self._last_t = c["last_t"]
        self.points_rejected, self.recoveries = c["points_rejected"], c["recoveries"]
        self.changes = [dict(ch) for ch in c["changes"]]
        self._indices = [tuple(ti) for ti in c["indices"]]
        for h in c["health"]:
            self.health.add(*(h if h is not None else (None, None)), gated=h is None)
        last = c["latest"]
        if last is not None:
            self._publish(_Outcome(**last))

    def checkpoint(self) -> bytes:
        """The whole calibrator state as a versioned, self-describing blob
        (JSON; arrays bit-exact; never a pickle): see :mod:`onlinecal.checkpoint`."""
        from .checkpoint import dumps
        return dumps(self)

    @classmethod
    def restore(cls, blob: bytes, setup: Setup | None = None,
                cfg: Config | FilterConfig | None = None) -> Calibrator:
        """A calibrator continuing bit-identically from ``checkpoint()``'s blob.
        ``setup``/``cfg``, if given, must equal the ones in the blob, else
        :class:`onlinecal.CheckpointError` names what differs."""
        from .checkpoint import loads
        return loads(cls, blob, setup, cfg)
