"""The full filter's process noise fitted to the data: ``[filter.process_noise]
link_angle / link_length / mount = "auto"``, the random-walk rate (variance
per second) of a group of parameters estimated online by covariance
matching of the state's corrections.

Groups: ``link_angle`` the thetas and alphas, ``link_length`` the a and d;
the mount's rotation and offset follow those two unless ``mount = "auto"``
gives them groups of their own (``mount_angle``, ``mount_length``). The
time offset is a constant. Each group has its own block of updates.

The statistic. Over a block, ``D`` sums the updates' corrections
``x^+ - x^-`` of the group's parameters and of the object's position and
translation coefficients (a drifting link partly moves the apparent
object: those corrections see it too; the attitude, the rate and the lever
are left out, as the axis pin, ``MotionEKF._fix_axis_gauge``, corrects
them without a covariance to match). Under the filter's model the
innovations are white, so ``D ~ N(0, V)`` with ``V = sum_k (P_k^- - P_k^+)``
over the same slots (a correction's covariance is ``K S K^T = P^- - P^+``).
A group moving as a random walk of rate ``q_used + delta`` (``q_used`` the
rate the filter used) adds about ``delta W``, ``W = T M M^T``, ``M`` the
group's columns of ``V P_0^-1`` (the response of the block's estimate to
the group's true values, ``P_0`` the covariance at the block's start) and
``T`` the block's time. ``W`` sets the step size; the rate where the
corrections match their covariance does not depend on it. The block's
``delta`` is the maximum-likelihood value of ``D ~ N(0, V + delta W)``:
one dimension, a bisection on its score in the basis that whitens ``V``
and diagonalises ``W`` (:func:`block_rate`).

Slow and bounded. A block ends after ``MIN_BLOCK`` updates once its data
hold ``BLOCK_SHARE`` of the group's estimate (``tr(P_0^-1 V) / n``): on a
steady arm the blocks grow with the filter's memory, with a rate they
shrink to a fixed span. The rate moves ``GAIN`` of the way to a block's
estimate above it and ``FALL_GAIN`` of the way to one below it, within
``[0, ceiling]``, the ceiling making the noise one block adds at most the
group's mean prior variance (``[filter.initial_std]``). It falls slower
than it rises because a block's estimate is a noisy one (a drift moves the
parameters along one direction, so a block holds about one chi-square
degree of freedom on it: most blocks fall short of the rate's mean) and
the filter's error grows faster as the rate falls than it shrinks as the
rate rises (a random walk of rate ``q`` followed over a memory ``tau``
lags a trend ``v`` by about ``v tau``, ``tau`` growing as ``q^-1/2``, while
its variance shrinks as ``q^1/2``): an average that drops half-way on every
short block leaves the filter overconfident after each low one.
A rate leaves 0 only when the test of ``delta = 0`` on the blocks since
it last left 0 passes at ``RISE_PROBABILITY`` (:func:`rises`); once above
0 it moves either way without a test. So a steady arm's rate stays 0 save after
a rare false rise, which the next blocks take back (a tenth of the way a
block), and a drifting arm's
rises until its corrections match their covariance.

What feeds it: only updates after the early window has closed (its fits
replace the state), only accepted frames (a frame the gate rejects moves
neither ``D`` nor ``V``). A block restarts when the parameters in the state
change; one whose numbers are not finite, or whose ``P_0`` is singular, is
dropped, never raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...model.config import FilterConfig
from ...model.parameters import ParameterSet
from ..contract import evolved
from ..gating import threshold

__all__ = ["AUTO", "GROUPS", "ProcessNoiseFit"]

AUTO = "auto"
#: the fitted groups, in the order of :attr:`ProcessNoiseFit.rates`
GROUPS = ("link_angle", "link_length", "mount_angle", "mount_length")
MIN_BLOCK = 20                 # updates in a block at least
BLOCK_SHARE = 1 / 3            # a block ends when its data hold this share of the estimate
GAIN = 0.5                     # the share of the way up to a block's estimate the rate moves
FALL_GAIN = 0.1                # the share of the way down
RISE_PROBABILITY = 0.01        # false-alarm probability per block of a rise from 0
_BISECTIONS = 60


def _groups(cfg: FilterConfig, params: ParameterSet) -> np.ndarray:
    """Per parameter the index into GROUPS of its fitted group, -1 for a
    fixed rate."""
    angle = 0 if cfg.q_link_angle == AUTO else -1
    length = 1 if cfg.q_link_length == AUTO else -1
    mount = cfg.q_mount == AUTO
    codes = params.per_parameter({"theta": angle, "alpha": angle, "a": length, "d": length,
                                  "pose_angle": 2 if mount else angle,
                                  "pose_length": 3 if mount else length, "time_offset": -1})
    return codes.astype(np.int64)


@dataclass(frozen=True, eq=False)
class Block:
    """One group's block under way: the parameters in the state at its
    start (``active``), the slots of its statistic (``slots``: the motion
    block but the attitude, then the group's parameters, the last
    ``size``), the covariance then (``P0``), the start time ``t0``, the sums
    ``D`` and ``V`` (module doc) and the updates in it."""
    active: np.ndarray
    slots: np.ndarray
    size: int
    P0: np.ndarray
    t0: float
    D: np.ndarray
    V: np.ndarray
    updates: int = 0

    @classmethod
    def start(cls, P, t: float, active, motion: np.ndarray, group: np.ndarray) -> Block:
        """A block from the state now (``motion``, ``group``: the slots)."""
        slots = np.concatenate([motion, group])
        return cls(np.array(active), slots, group.size, P[np.ix_(slots, slots)], float(t),
                   np.zeros(slots.size), np.zeros((slots.size, slots.size)))

    def grown(self, prior, posterior) -> Block:
        """The block with one more update (``prior``, ``posterior``: ``(x, P)``
        before and after it)."""
        sub = np.ix_(self.slots, self.slots)
        return evolved(self, D=self.D + (posterior[0][self.slots] - prior[0][self.slots]),
                       V=self.V + (prior[1][sub] - posterior[1][sub]), updates=self.updates + 1)

    def share(self) -> float | None:
        """``tr(A) / n`` over the group, the block data's share of its
        estimate (module doc); None when not finite or ``P0`` is singular."""
        g = slice(self.slots.size - self.size, None)
        try:
            share = np.trace(np.linalg.solve(self.P0[g, g], self.V[g, g])) / self.size
        except np.linalg.LinAlgError:
            return None
        return share if math.isfinite(share) else None

    def response(self, tau: float) -> np.ndarray:
        """``W``: the covariance a unit rate of the group's walk adds to ``D``
        (module doc)."""
        A = np.linalg.solve(self.P0, self.V).T[:, self.slots.size - self.size:]
        return tau * (A @ A.T)

    def record(self) -> dict:
        return {"active": self.active, "slots": self.slots, "size": self.size, "P0": self.P0,
                "t0": self.t0, "D": self.D, "V": self.V, "updates": self.updates}

    @classmethod
    def from_record(cls, rec: dict) -> Block:
        def array(key, dtype=float):
            return np.asarray(rec[key], dtype=dtype)
        return cls(array("active", np.int64), array("slots", np.int64), int(rec["size"]),
                   array("P0"), float(rec["t0"]), array("D"), array("V"), int(rec["updates"]))


@dataclass(frozen=True, eq=False)
class ProcessNoiseFit:
    """The fitted rates (``rates``, per GROUPS), the evidence of the rise
    test (per GROUPS, :func:`rises`) and each group's block
    under way (``blocks``, None: none). ``codes`` per parameter its group
    (-1: a fixed rate); ``prior`` per parameter its prior variance."""
    codes: np.ndarray
    prior: np.ndarray
    rates: np.ndarray
    evidence: np.ndarray
    blocks: tuple = (None,) * len(GROUPS)

    @classmethod
    def of(cls, cfg: FilterConfig, params: ParameterSet) -> ProcessNoiseFit | None:
        """The fit a config asks for; None when every rate is fixed."""
        codes = _groups(cfg, params)
        if not (codes >= 0).any():
            return None
        return cls(codes, params.prior_std(cfg) ** 2, np.zeros(len(GROUPS)),
                   np.zeros((len(GROUPS), 3)))

    def by_group(self) -> dict:
        """The fitted rates by group name (variance per second: rad^2/s for
        the angles, the arm's length unit squared per second for the
        lengths), of the groups a parameter is in."""
        return {GROUPS[g]: float(self.rates[g]) for g in np.unique(self.codes[self.codes >= 0])}

    def rates_of(self, fixed: np.ndarray, active, first: int) -> np.ndarray:
        """``fixed`` (the diagonal of Q over the state, :func:`.priors.process_rates`)
        with the fitted rates in the slots of the parameters ``active`` (the
        state's from ``first`` on)."""
        codes = self.codes[active]
        fitted = codes >= 0
        out = fixed.copy()
        out[first + np.flatnonzero(fitted)] = self.rates[codes[fitted]]
        return out

    def after_update(self, prior: tuple, posterior: tuple, t: float, active, first: int,
                     motion: np.ndarray) -> ProcessNoiseFit:
        """The fit after one accepted update (``prior``, ``posterior``: the
        state ``(x, P)`` before and after it, at time ``t``; the parameters
        ``active`` from slot ``first`` on, ``motion`` the motion slots in
        the statistic): each group's block grown, or ended (its rate moved)
        and started again."""
        codes = self.codes[active]
        blocks, fit = list(self.blocks), self
        for g in np.unique(codes[codes >= 0]):
            b = blocks[g]
            if b is not None and np.array_equal(b.active, active):
                b = b.grown(prior, posterior)
                share = b.share()
                if share is not None and (b.updates < MIN_BLOCK or share < BLOCK_SHARE):
                    blocks[g] = b
                    continue
                if share is not None:
                    fit = fit._fitted(g, b, t - b.t0, active)
            blocks[g] = Block.start(posterior[1], t, active, motion,
                                    first + np.flatnonzero(codes == g))
        return evolved(fit, blocks=tuple(blocks))

    def _fitted(self, g: int, b: Block, T: float, active) -> ProcessNoiseFit:
        """The fit after group ``g``'s block ``b`` of ``T`` seconds ended (module doc)."""
        if not (T > 0 and np.isfinite(b.D).all() and np.isfinite(b.V).all()):
            return self
        ceiling = float(np.mean(self.prior[active][self.codes[active] == g])) / T
        used = float(self.rates[g])
        try:
            delta, evidence = block_rate(b.D, b.V, b.response(T), used, ceiling)
        except np.linalg.LinAlgError:
            return self
        summed, rates = self.evidence.copy(), self.rates.copy()
        summed[g] += evidence
        if used == 0.0:
            if not (delta > 0 and rises(summed[g])):
                return evolved(self, evidence=summed)     # leaving 0 needs the test
            summed[g] = 0.0
        rates[g] = min(max(used + (GAIN if delta > 0 else FALL_GAIN) * delta, 0.0), ceiling)
        return evolved(self, rates=rates, evidence=summed)

    # -- checkpoint ----------------------------------------------------------

    def record(self) -> dict:
        """The checkpoint's record (arrays and plain values)."""
        return {"rates": self.rates, "evidence": self.evidence,
                "blocks": [None if b is None else b.record() for b in self.blocks]}

    def loaded(self, rec: dict) -> ProcessNoiseFit:
        """This fit in the state of :meth:`record`'s ``rec``."""
        blocks = tuple(None if b is None else Block.from_record(b) for b in rec["blocks"])
        return evolved(self, rates=np.asarray(rec["rates"], float),
                       evidence=np.asarray(rec["evidence"], float),
                       blocks=blocks)


def block_rate(D: np.ndarray, V: np.ndarray, W: np.ndarray, used: float,
               ceiling: float) -> tuple[float, np.ndarray]:
    """``(delta, evidence)``: the maximum-likelihood ``delta`` of
    ``D ~ N(0, V + delta W)`` with ``used + delta`` in ``[0, ceiling]``,
    and the block's evidence against ``delta = 0``: ``(sum_i mu_i z_i^2,
    sum_i mu_i, sum_i mu_i^2)`` (the first has the other two's mean and half
    its variance on a steady arm). In the basis
    where ``V`` is ``I`` and ``W`` is ``diag(mu)``, the score is
    ``sum_i mu_i (z_i^2 - c_i) / c_i^2``, ``c_i = 1 + delta mu_i``: a bisection
    finds its root. Where ``V + delta W`` would stop being positive
    definite before the score turns (the moves smaller than any fall the
    model allows), ``delta = -used``. Directions of ``V`` below ``1e-12`` of
    its largest are dropped (nothing moves there)."""
    lam, E = np.linalg.eigh(V)
    keep = lam > 1e-12 * max(lam[-1], 0.0)
    if not keep.any():
        return 0.0, np.zeros(3)
    scale = E[:, keep] / np.sqrt(lam[keep])           # whitens V
    mu, U = np.linalg.eigh(scale.T @ W @ scale)
    z2 = (U.T @ (scale.T @ D)) ** 2
    evidence = np.array([mu @ z2, mu.sum(), mu @ mu])
    top = mu.max()
    if not top > 0:
        return 0.0, evidence

    def score(d):
        c = 1.0 + d * mu
        return float(np.sum(mu * (z2 - c) / c ** 2))

    lo, hi = max(-used, -0.999 / top), ceiling - used
    if hi <= lo or score(lo) <= 0:
        return (-used if lo > -used else lo), evidence
    if score(hi) >= 0:
        return hi, evidence
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if score(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi), evidence


def rises(evidence: np.ndarray) -> bool:
    """Whether summed blocks' ``(S, m1, m2)`` (:func:`block_rate`) reject
    ``delta = 0`` at ``RISE_PROBABILITY``: ``S = sum mu z^2``, on a steady arm
    a weighted sum of chi-square(1) variables of mean ``m1`` and variance
    ``2 m2``, against the scaled chi-square of those two moments
    (``(m2 / m1) chi2(m1^2 / m2)``, exact for one direction): the
    large-``W`` directions, where a walk would show, weigh most."""
    S, m1, m2 = evidence
    if not (m1 > 0 and m2 > 0):
        return False
    return bool(S > m2 / m1 * threshold(float(m1 * m1 / m2), 1.0 - RISE_PROBABILITY))
