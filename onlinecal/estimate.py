"""What one calibrator step returns (docs/formats.md), and the snapshot
``Calibrator.latest()`` publishes to other threads."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .model.kinematics import RobotModel
from .model.parameters import ParameterSet
from .numerics.rotations import skew

__all__ = ["TOOL_TEST_SEED", "TOOL_TEST_SIZE", "Estimate", "Snapshot", "tool_test_set"]

#: the configurations :attr:`Snapshot.predicted_tool_rms` averages over:
#: ``TOOL_TEST_SIZE`` joint vectors drawn once (seed ``TOOL_TEST_SEED``)
#: uniformly inside the arm's joint limits (+-pi for a joint without)
TOOL_TEST_SIZE, TOOL_TEST_SEED = 100, 0


def tool_test_set(robot) -> np.ndarray:
    """(``TOOL_TEST_SIZE``, n) joint configurations of ``robot`` (a
    :class:`RobotModel` or a URDF :class:`onlinecal.model.chain.JointChain`,
    whose limits bound them)."""
    n = robot.n
    lower = np.asarray(getattr(robot, "lower", np.full(n, -np.inf)), float)
    upper = np.asarray(getattr(robot, "upper", np.full(n, np.inf)), float)
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    upper = np.where(np.isfinite(upper), upper, np.pi)
    return np.random.default_rng(TOOL_TEST_SEED).uniform(lower, upper, (TOOL_TEST_SIZE, n))


class _Deferred:
    """A dataclass field holding a value or a zero-argument function that
    makes it on first read (then kept). The calibrator defers what a control
    loop reading only ``errors`` never needs: the per-name dicts and the
    motion in docs/formats.md's keys (a back-propagation to t = 0 and a
    quaternion); a caller passing a plain dict sees no difference."""

    def __set_name__(self, owner, name):
        self._slot = "_deferred_" + name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return None                 # dataclass default: "not given"
        value = obj.__dict__[self._slot]
        if callable(value):
            value = value()             # pure: two threads racing here agree
            obj.__dict__[self._slot] = value
        return {} if value is None else value

    def __set__(self, obj, value):
        obj.__dict__[self._slot] = value


@dataclass(frozen=True)
class Estimate:
    """One frame's outcome.

    ``link_errors`` name -> estimate (rad / length unit), ``link_std`` name ->
    1-sigma (None where pinned), ``identifiable`` name -> bool, ``stage`` the
    estimator stage that produced it, ``motion`` the motion estimate
    (docs/formats.md "Motion"; may be given as a function making it, evaluated on
    first read), ``accepted``/``reason`` whether the frame was used and why
    not, ``nis``/``nis_dof`` the normalised innovation squared of the update
    and its degrees of freedom (None when rejected), ``points_rejected`` the
    points of this frame the outlier gate dropped, ``health`` the divergence
    watch (:mod:`onlinecal.estimators.health`): ``"ok"`` or ``"inconsistent"``,
    or ``"changed"`` when this frame's change test found a jump, ``change``
    then ``{"parameters": [...], "size": {name: value}, "std": {name:
    value}, "t": s, "frame": k}`` (the jump, its 1-sigma, the time and log
    index of the first changed frame; :mod:`onlinecal.estimators.change`),
    ``deferred`` True when the estimator's work is spread over steps and
    some is still under way (the early window's fit, the two-stage
    switch's replay): the estimate is the fast one without it, and a later
    step applies it (``[filter] step_budget``), ``not_estimated`` the
    identifiable parameters the estimator does not estimate yet (the
    two-stage a/d errors before stage 2 runs), reported at their prior:
    error 0, ``link_std`` the prior's, ``time_offset`` the camera-to-joint
    time offset when it is estimated (``[filter] estimate_time_offset``;
    else None): ``{"value": s, "std": s, "identifiable": bool}``, value and
    std None before the first fit and while the data do not determine it.
    """

    t: float
    stage: str
    link_errors: dict = _Deferred()
    link_std: dict = _Deferred()
    identifiable: dict = _Deferred()
    motion: dict = _Deferred()
    accepted: bool = True
    reason: str | None = None
    nis: float | None = None
    nis_dof: int | None = None
    frames_used: int = 0
    points_rejected: int = 0
    health: str = "ok"
    change: dict | None = None
    deferred: bool = False
    not_estimated: tuple = ()
    time_offset: dict | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Snapshot(Estimate):
    """An :class:`Estimate` with the filter state behind it, immutable, built
    completely before it is published (``Calibrator.latest()``): safe to read
    from another thread while ``step()`` runs.

    ``errors`` the estimated parameters in ``parameters.names`` order (4n
    link errors, then the mount's six if it is estimated; pinned 0),
    ``covariance`` the filter's full state covariance over ``state_names``
    (None while initialising); arrays are read-only (views of arrays no
    later step writes into).
    ``corrected_robot`` is the nominal arm with ``errors`` applied
    (``parameters.model``), built on first read; ``predicted_tool_rms``
    the stopping rule's figure (computed on first read).
    """

    errors: np.ndarray = field(default=None, compare=False, repr=False)
    covariance: np.ndarray | None = field(default=None, compare=False, repr=False)
    state_names: tuple = field(default=(), compare=False, repr=False)
    parameters: ParameterSet | None = field(default=None, compare=False, repr=False)

    @classmethod
    def complete(cls, **fields) -> Snapshot:
        """``Snapshot(**fields)`` for every field but ``extra`` (empty),
        made without the generated ``__init__``, which sets a frozen
        dataclass's fields one ``object.__setattr__`` at a time on every
        calibrator step. ``tests/test_embedding.py`` checks the two agree."""
        obj = object.__new__(cls)
        d = obj.__dict__
        for name, slot in _DEFERRED_SLOTS.items():
            d[slot] = fields.pop(name)
        d.update(fields)
        d["extra"] = {}
        return obj

    @cached_property
    def corrected_robot(self) -> RobotModel:
        return self.parameters.model(self.errors)

    @cached_property
    def predicted_tool_rms(self) -> float | None:
        """The predicted error of the rig frame's origin (the tool, in the
        base frame, length unit): ``sqrt(mean_k tr(G_k C G_k^T))`` over the
        configurations of :func:`tool_test_set`, ``G_k`` the origin's
        position Jacobian over the parameters at the estimate and ``C``
        their covariance. Pinned parameters count as known (the gauge the
        estimate is reported in), those not estimated yet at their prior
        variance, the time offset not at all (it moves no pose). None before
        the first estimate (no covariance). An application stops recording
        once it is below what it needs."""
        if self.covariance is None:
            return None
        params = self.parameters
        names = params.names[:params.kinematic_size]
        slot = {n: i for i, n in enumerate(self.state_names)}
        cols = [k for k, n in enumerate(names) if n in slot or n in self.not_estimated]
        C = np.zeros((len(cols), len(cols)))
        inside = [j for j, k in enumerate(cols) if names[k] in slot]
        at = [slot[names[cols[j]]] for j in inside]
        C[np.ix_(inside, inside)] = self.covariance[np.ix_(at, at)]
        for j, k in enumerate(cols):
            if names[k] in self.not_estimated:
                C[j, j] = self.link_std[names[k]] ** 2
        Q = tool_test_set(params.robot)
        e = np.zeros(params.size)
        e[:len(self.errors)] = self.errors
        arm = self.corrected_robot
        J = params.jacobian(arm, Q, e, np.zeros_like(Q) if params.time_offset else None)
        t = arm.fk(Q)[:, :3, 3]
        G = (J[:, 3:, :] - skew(t) @ J[:, :3, :])[:, :, cols]     # d = v + w x t
        return float(np.sqrt(np.einsum("kij,jl,kil->", G, C, G) / Q.shape[0]))


#: field name -> where a :class:`_Deferred` field keeps its value
_DEFERRED_SLOTS = {k: v._slot for k, v in vars(Estimate).items() if isinstance(v, _Deferred)}
