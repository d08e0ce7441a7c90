"""When the full-information filter fits its early window (docs/model.md
section 10, "Initialisation"): a value the filter replaces, never writes
into (:mod:`onlinecal.estimators.contract`), so an undone step undoes it.

The first ``identify_after`` frames are buffered; a MAP fit of them
(:mod:`.window_fit`) starts once ``START_SHARE`` of them are in and starts
the filter. Until ``refit_until`` frames a fit is started again each time
the window grows by half, or sooner when a state's 1-sigma has shrunk by a
third since the last fit, when a frame waits for a fit, or when the last
fit's passes ran out. A window that a fit cannot explain (its screening
cannot tell which frame is bad) is screened again once it has grown by
half; the first fit goes on at ``DEFER_FACTOR`` times the identification
window whatever its screening says, and the window closes at
``DEFER_FACTOR`` times ``refit_until`` whatever fit is under way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...model.config import FilterConfig
from ..contract import evolved

__all__ = ["DEFER_FACTOR", "MIN_START", "OFFSET_REFIT_UNTIL", "REFIT_SHARE", "START_SHARE",
           "WindowSchedule"]

#: the initial window may grow to this many times ``identify_after`` frames
#: while it cannot tell which of its frames is bad
DEFER_FACTOR = 2
#: the early window's refits go on to at least this many frames while the
#: time offset is estimated: over a stretch of smooth motion its column is
#: nearly a combination of the theta columns (their joint velocities change
#: slowly), so the linearisation errors a plain EKF accumulates move it by
#: several of its 1-sigmas where a refit of the window does not
OFFSET_REFIT_UNTIL = 200
#: the first fit starts once this share of the identification window
#: (``identify_after`` frames) is buffered, at least ``MIN_START`` frames
#: (the start's lever and translation polynomial need three poses): its
#: first pass takes each frame as it arrives, and its rank test, over the
#: whole window, runs when the window is complete. Work that would wait
#: for the last frame is done in the steps before it.
START_SHARE, MIN_START = 0.8, 3
#: the share of ``[filter] step_budget`` a refit's step takes: the filter
#: runs meanwhile and no estimate waits for a refit, so its steps are kept
#: below the first fit's, whose end the filter's start waits for
REFIT_SHARE = 0.8


@dataclass(frozen=True)
class WindowSchedule:
    """The early window's schedule (module doc); ``n`` below is the number
    of frames in the window.

    ``identify_after``: frames of the identification window;
    ``refit_until``: the window's last refit (at least
    ``OFFSET_REFIT_UNTIL`` with the time offset estimated); ``last_fit``:
    frames the last fit kept; ``capped``: its passes ran out before its
    step converged (the next starts at once and takes the whole budget);
    ``fit_std``: the state's 1-sigma after it; ``unexplained_at``: the
    window's size when its last screening could not tell which frame is
    bad (None: it could); ``waiting``: a frame beyond the gate waits for a
    fit."""

    identify_after: int
    refit_until: int
    last_fit: int
    capped: bool = False
    fit_std: np.ndarray | None = None
    unexplained_at: int | None = None
    waiting: bool = False

    @classmethod
    def of(cls, cfg: FilterConfig, identify_after: int) -> WindowSchedule:
        """The schedule of a filter under ``cfg`` before its first frame."""
        refit_until = max(cfg.refit_until, OFFSET_REFIT_UNTIL) \
            if cfg.estimate_time_offset else cfg.refit_until
        return cls(identify_after, refit_until, identify_after)

    def first_fit_at(self) -> int:
        """Frames buffered when the first fit starts: ``START_SHARE`` of the
        identification window (at least ``MIN_START``), or the window
        itself once a fit of it could not tell which frame is bad."""
        if self.unexplained_at is not None:
            return self.identify_after
        return max(MIN_START, int(START_SHARE * self.identify_after))

    def may_screen(self, n: int) -> bool:
        """Whether the window is worth screening again: it was explained at
        its last screening, or has grown by half since (bounds the work on a
        stream the window cannot sort out: a first fit's screening costs up
        to ``1 + frame_check.DELETIONS`` fits of the window, a refit's a
        solve and the deletion diagnostics per round of its trimming,
        ``window_fit.TRIM_SHARE``)."""
        return self.unexplained_at is None or n >= 1.5 * self.unexplained_at

    def deferred_too_long(self, n: int) -> bool:
        """The first fit's window has grown to ``DEFER_FACTOR`` times the
        identification window: its fit starts the filter, screened or not."""
        return n >= DEFER_FACTOR * self.identify_after

    def starts_first_fit(self, n: int) -> bool:
        """Whether a buffered window of ``n`` frames starts the first fit
        (none under way)."""
        return n >= self.first_fit_at() and (self.may_screen(n) or self.deferred_too_long(n))

    def starts_refit(self, n: int, std: np.ndarray) -> bool:
        """Whether a refit starts (none under way) at ``n`` frames with the
        state's 1-sigma ``std`` (module doc)."""
        shrunk = np.any(1.5 * std < self.fit_std)
        return self.may_screen(n) and (n >= 1.5 * self.last_fit or shrunk or self.waiting
                                       or self.capped)

    def budget(self, step_budget: int, initial: bool) -> int:
        """A fit's units this step: the whole ``step_budget`` for the first
        fit and after a capped one, else ``REFIT_SHARE`` of it."""
        return step_budget if initial or self.capped else max(1, int(step_budget * REFIT_SHARE))

    def closes(self, n: int, fitting: bool) -> bool:
        """Whether the window closes: at ``refit_until`` frames with no fit
        under way, or at ``DEFER_FACTOR`` times that whatever is under way
        (a stream its fits cannot explain: every frame beyond the gate
        waits for the next fit)."""
        return n >= self.refit_until and (not fitting or n >= DEFER_FACTOR * self.refit_until)

    def fitted(self, kept: int, capped: bool, std: np.ndarray) -> WindowSchedule:
        """After a fit that kept ``kept`` frames, the state's 1-sigma ``std``."""
        return evolved(self, last_fit=kept, capped=capped, fit_std=std, unexplained_at=None,
                       waiting=False)

    def unexplained(self, n: int) -> WindowSchedule:
        """After a fit whose screening could not tell which frame is bad."""
        return evolved(self, unexplained_at=n, waiting=False)

    def record(self) -> dict:
        """The checkpoint's fields (:meth:`loaded`)."""
        return {"last_fit": self.last_fit, "capped": self.capped, "fit_std": self.fit_std,
                "unexplained_at": self.unexplained_at, "waiting": self.waiting}

    def loaded(self, st: dict) -> WindowSchedule:
        """This schedule with a checkpoint's fields (:meth:`record`)."""
        return evolved(self, **{k: st[k] for k in self.record()})
