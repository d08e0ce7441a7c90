"""What one calibrator step returns (PRODUCT.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Estimate"]


@dataclass(frozen=True)
class Estimate:
    """One frame's outcome.

    ``link_errors`` name -> estimate (rad / length unit), ``link_std`` name ->
    1-sigma (None where pinned), ``identifiable`` name -> bool, ``stage`` the
    estimator stage that produced it, ``motion`` the motion estimate
    (PRODUCT.md "Motion"), ``accepted``/``reason`` whether the frame was used
    and why not, ``nis``/``nis_dof`` the normalised innovation squared of the
    update and its degrees of freedom (None when rejected),
    ``points_rejected`` the points of this frame the outlier gate dropped,
    ``health`` the divergence watch (:mod:`onlinecal.health`): ``"ok"`` or
    ``"inconsistent"``.
    """

    t: float
    stage: str
    link_errors: dict
    link_std: dict
    identifiable: dict
    motion: dict
    accepted: bool = True
    reason: str | None = None
    nis: float | None = None
    nis_dof: int | None = None
    frames_used: int = 0
    points_rejected: int = 0
    health: str = "ok"
    extra: dict = field(default_factory=dict)
