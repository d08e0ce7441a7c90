"""What the calibrator may ask of an estimator, and what a step tells it.

An estimator is a Kalman-type filter over link errors and motion (the full
one, :mod:`.full`; Kay's two stages, :mod:`.two_stage`) or, for a device
log, over link errors and the device's poses (:mod:`.device`; no motion:
its ``layout`` and motion points are None). The calibrator
(:class:`onlinecal.Calibrator`) validates frames, undoes rejected steps,
watches consistency and publishes snapshots; it reaches an estimator only
through :class:`Estimator`.

Undo and snapshots rely on one rule: a step assigns new arrays to its
attributes and never writes into arrays it holds; the only containers it
grows in place are the lists named in ``lists_in_place``. The calibrator
then undoes a step by restoring the attribute dictionary taken before it
(those lists copied), and a snapshot may keep references to the arrays.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from ..model.dynamics import MotionLayout
from .identifiability import Identifiability

__all__ = ["Estimator", "StepResult", "evolved"]


class StepResult(NamedTuple):
    """The outcome of :meth:`Estimator.step` on one validated frame (a named
    tuple: one is made every step, and no immutable record is cheaper to
    make).

    ``reason``: why the frame cannot be used (one of
    ``onlinecal.calibrator.REJECTION_REASONS``; the calibrator then undoes
    the step), None if it was used. ``nis``/``dof``: the normalised
    innovation squared of its update(s) and its degrees of freedom, None
    while the estimator only buffers frames. ``points_dropped``: points of
    this frame the outlier gate removed. ``late_rejected``: frames of the
    early window that this step's refit removed after they had been used;
    ``late_accepted``: frames rejected by earlier steps that this step's
    refit used after all. ``held``: the frame is rejected, but the step
    changed the estimator (it keeps the frame for a later refit), so the
    calibrator does not undo it. ``deferred``: work this step started is
    still under way (a fit of the early window spread over the next steps,
    a stage's start): the state is the fast one without it. ``change``:
    the jump this step's change test found and the estimator now models
    (:func:`onlinecal.estimators.change.change_record`), None otherwise.
    """

    reason: str | None = None
    nis: float | None = None
    dof: int | None = None
    points_dropped: int = 0
    late_rejected: int = 0
    deferred: bool = False
    late_accepted: int = 0
    held: bool = False
    change: dict | None = None

    @classmethod
    def of(cls, outcome, points_dropped: int = 0, late_rejected: int = 0,
           deferred: bool = False) -> StepResult:
        """From what an estimator's frame update returns: a rejection reason
        (str), None (the frame is buffered, nothing updated) or ``(nis, dof)``."""
        if isinstance(outcome, str):
            return cls(reason=outcome)
        nis, dof = outcome if outcome is not None else (None, None)
        return cls(None, nis, dof, points_dropped, late_rejected, deferred)


@runtime_checkable
class Estimator(Protocol):
    """An online estimator of link errors and motion behind the calibrator.

    State: ``x`` (None until it starts) and its covariance ``P``, named
    entry by entry by ``state_names``; ``dim`` its size, ``meas_dim`` the
    measurement size of a full frame; ``stage`` a word for what runs now;
    ``layout`` the motion state's layout (None without motion states);
    ``noise`` the image-noise model (None for a device, whose noise groups
    are its own); ``identifiability`` the last rank test (None before it)."""

    x: np.ndarray | None
    stage: str
    layout: MotionLayout | None
    identifiability: Identifiability | None
    lists_in_place: tuple[str, ...]

    @property
    def P(self) -> np.ndarray | None: ...

    @property
    def dim(self) -> int: ...

    @property
    def meas_dim(self) -> int: ...

    @property
    def state_names(self) -> tuple: ...

    def step(self, sample) -> StepResult:
        """Consume one validated frame."""

    def link_errors(self) -> np.ndarray:
        """Every link error (4n, then the mount's if estimated); 0 where pinned."""

    def link_slots(self) -> tuple[np.ndarray, np.ndarray]:
        """``(parameters, slots)``: the estimated parameters (indices into the
        parameter names) and their entries in ``x``."""

    def link_covariance(self, parameters) -> np.ndarray:
        """The covariance of the given parameters (indices): estimated ones
        from the state, those :meth:`not_estimated` yet at their prior
        variance, uncorrelated."""

    def not_estimated(self) -> tuple[np.ndarray, np.ndarray]:
        """``(parameters, std)``: parameters the data identify that this
        estimator does not estimate yet (indices; reported at their prior,
        error 0), and their prior 1-sigma."""

    def motion_point(self):
        """The motion state now (:class:`onlinecal.model.dynamics.MotionPoint`;
        None without motion states)."""

    def deferred_motion_point(self, errors):
        """A function making :meth:`motion_point` later, from the state now
        (``errors``: this step's :meth:`link_errors`)."""

    def state(self) -> dict:
        """Everything :meth:`load_state` needs to continue bit-identically
        (plain containers and arrays: the checkpoint serialises it)."""

    def load_state(self, state: dict) -> None:
        """Continue from :meth:`state`'s record."""


#: a record class -> the names of its fields (:func:`evolved`)
_FIELD_NAMES: dict[type, frozenset] = {}


def evolved(record, **changes):
    """``dataclasses.replace(record, **changes)`` for a frozen dataclass
    without ``__post_init__`` or cached properties (the estimators' records
    of work under way, replaced several times a step): the fields copied,
    where the generated ``__init__`` sets them one ``object.__setattr__``
    at a time. An unknown field is a TypeError, as there."""
    cls = type(record)
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = frozenset(f.name for f in dataclasses.fields(cls))
    if not names.issuperset(changes):
        raise TypeError(f"{cls.__name__} has no field {sorted(set(changes) - names)}")
    new = object.__new__(cls)
    new.__dict__.update(record.__dict__)
    new.__dict__.update(changes)
    return new
