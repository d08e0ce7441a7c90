"""The device filter's answer to a change (:mod:`onlinecal.estimators.change`):
the test on the last frames and, when it names a jump, the information
rebuilt with the parameter's value before it one more unknown
(:mod:`.filter`, module doc). The candidates are the active parameters,
not the values before earlier changes."""

from __future__ import annotations

import math

import numpy as np

from ...model.devices import Measurement
from ..change import CONFIRM, SEPARATION, WINDOW, Jump, change_record, change_threshold
from ..contract import StepResult
from ..gating import threshold
from .information import DeviceInformation
from .kernels import find_jump

__all__ = ["DeviceChanges"]


class DeviceChanges(DeviceInformation):
    """The change test and response of :class:`.filter.DeviceFilter` (on
    its information: frames, terms, weights and normal equations)."""

    def _change_test(self, terms: tuple):
        """``(jump, x0, frames)`` when the change test fires on the last
        ``WINDOW`` frames (held ones and the new frame, its ``terms``
        (:meth:`_terms_of`), included; ``x0`` the no-change
        estimate of all of them, ``frames`` how many were tested), else None:
        :func:`onlinecal.estimators.change.jump_statistics` and
        :func:`~onlinecal.estimators.change.best_jump` of their whitened rows,
        compiled (:func:`.kernels.find_jump`)."""
        if self.cfg.change_probability <= 0:
            return None
        tail = [self._terms_of(g, rg, Hg) for g, rg, Hg in
                zip(self._gated, *self._linearise(self._gated))] if self._gated else []
        tail = (tail + [terms])[-WINDOW:]
        accepted = WINDOW - len(tail)
        recent = self._terms[max(0, len(self._terms) - accepted):] if accepted else []
        recent = recent + tail
        w = self._weights()
        A, rhs = self._normal_equations(w)
        for terms in tail:
            for g, Hg, yg in terms:
                A, rhs = A + w[g] * (Hg.T @ Hg), rhs + w[g] * (Hg.T @ yg)
        P = np.linalg.inv(A)
        x0 = P @ rhs
        blocks = [t for terms in recent for t in terms]
        weight = np.repeat([math.sqrt(w[g]) for g, _, _ in blocks],
                           [yg.size for _, _, yg in blocks])
        candidates = self.active.size
        found = find_jump(np.concatenate([Hg for _, Hg, _ in blocks]),
                          np.concatenate([yg for _, _, yg in blocks]), weight,
                          np.cumsum([0] + [sum(yg.size for _, _, yg in terms)
                                           for terms in recent]), x0, P, candidates,
                          threshold(max(weight.size - 1, 1), self.cfg.gate_probability),
                          change_threshold(self.cfg.change_probability, len(recent) * candidates),
                          CONFIRM, SEPARATION)
        return None if found[0] < 0 else (Jump(*found), x0, len(recent))

    def _changed(self, f: Measurement, jump, x0, tested: int) -> StepResult:
        """Apply a detected jump (module doc) and report it."""
        frames = self._frames + self._gated + [f]
        lag = tested - jump.onset
        onset = len(frames) - lag
        k = int(self.active[jump.parameter])
        slot = self._old.size
        eras = list(self._eras) + [None] * (len(frames) - len(self._eras))
        for i in range(onset):
            v = np.full(self.params.size, -1) if eras[i] is None else eras[i].copy()
            if v[k] < 0:
                v[k] = slot
            eras[i] = v
        n = self.active.size
        previous = x0[jump.parameter] + jump.shift
        self._old = np.concatenate([x0[n:], [previous]])
        self._old_parameters = np.concatenate([self._old_parameters, [k]])
        e = np.zeros(self.params.size)
        e[self.active] = x0[:n]
        e[k] = previous + jump.size
        self.e = e
        held = len(self._gated)
        self._gated = []
        self._rebuild(frames, eras)
        return StepResult(late_accepted=held, change=change_record(
            self.names[k], jump, lag, frames[onset].t))
