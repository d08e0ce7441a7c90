"""Fault injection on a sample stream: the dirt of real streams,
each fault recorded with the way the calibrator should count it.

An injector is ``f(k, sample, rng) -> (sample or None, Fault or None)``:
``None`` drops the frame. :func:`inject` applies a list of them in order to
every frame (each its own random stream of one seed); a dropped frame is
not offered to the injectors after the one that dropped it.

How each fault must show (``Fault.expect``):

* ``outlier_point`` (one point of one camera moved by ``size``, a random
  direction): the point is dropped, the frame kept -> ``points_rejected``;
* ``garbage`` (every image coordinate uniform in the image) and
  ``joint_glitch`` (one joint reading off by ``angle``; the images stay
  true) -> the frame is ``outlier_frame``;
* ``drop`` (frame missing) and ``jitter`` (the frame taken at
  ``t + U(-fraction, fraction) * interval``, time stamp and images both at
  that time) -> nothing to count: the filter propagates over the actual dt.

A frame with several faults counts by the strongest (frame over point).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

import onlinecal as oc

from .scenario import World
from .stream import noise_free_images

__all__ = [
    "Fault",
    "drop",
    "expected_counts",
    "fuzz_stream",
    "garbage",
    "inject",
    "jitter",
    "joint_glitch",
    "outlier_point",
    "standard_faults",
]


@dataclass(frozen=True)
class Fault:
    """One injected fault: frame ``index`` of the clean stream, ``kind``,
    ``expect`` (``"points_rejected"``, ``"outlier_frame"`` or None)."""

    index: int
    kind: str
    expect: str | None


Injector = Callable[[int, oc.Sample, np.random.Generator], tuple]


def outlier_point(rate: float, size: float) -> Injector:
    def inject_one(k, s, rng):
        if rng.random() >= rate:
            return s, None
        seen = np.flatnonzero(np.all(np.isfinite(s.uv_left) & np.isfinite(s.uv_right), axis=1))
        j, cam, angle = rng.choice(seen), rng.integers(2), rng.uniform(0, 2 * np.pi)
        uv = [np.array(s.uv_left), np.array(s.uv_right)]
        uv[cam][j] += size * np.array([np.cos(angle), np.sin(angle)])
        return oc.Sample(s.t, s.q, uv[0], uv[1]), Fault(k, "outlier_point", "points_rejected")
    return inject_one


def garbage(rate: float, half_width: float) -> Injector:
    def inject_one(k, s, rng):
        if rng.random() >= rate:
            return s, None
        uv = rng.uniform(-half_width, half_width, (2,) + np.shape(s.uv_left))
        return oc.Sample(s.t, s.q, uv[0], uv[1]), Fault(k, "garbage", "outlier_frame")
    return inject_one


def drop(rate: float) -> Injector:
    def inject_one(k, s, rng):
        return (None, Fault(k, "drop", None)) if rng.random() < rate else (s, None)
    return inject_one


def joint_glitch(rate: float, angle: float) -> Injector:
    def inject_one(k, s, rng):
        if rng.random() >= rate:
            return s, None
        q = np.array(s.q)
        q[rng.integers(q.size)] += angle * rng.choice([-1.0, 1.0])
        return oc.Sample(s.t, q, s.uv_left, s.uv_right), Fault(k, "joint_glitch", "outlier_frame")
    return inject_one


def jitter(world: World, fraction: float) -> Injector:
    """Take each frame at a jittered time (stamp and images; the noise kept)."""
    interval = world.scenario.sample_interval

    def inject_one(k, s, rng):
        t = s.t + rng.uniform(-fraction, fraction) * interval
        moved = noise_free_images(world, t, s.q) - noise_free_images(world, s.t, s.q)
        return oc.Sample(t, s.q, s.uv_left + moved[0], s.uv_right + moved[1]), \
            Fault(k, "jitter", None)
    return inject_one


def standard_faults(world: World) -> list[Injector]:
    """The standard fault mix (docs/robustness.md): 20% frames dropped,
    time-stamp jitter of 10% of the interval, 1% frames with one joint off
    by 1 deg, 5% with one outlier point at 100 sigma, 2% frame-wide
    garbage."""
    s = world.scenario
    return [drop(0.20), jitter(world, 0.10), joint_glitch(0.01, np.radians(1.0)),
            outlier_point(0.05, 100 * world.setup.rig.image_sigma),
            garbage(0.02, 0.5 * s.image_width)]


def inject(samples: Iterable[oc.Sample], injectors: list[Injector], seed: int = 0):
    """``(frames, faults, origin)``: the faulty stream, every fault injected,
    and for each frame its index in the clean stream."""
    rngs = [np.random.default_rng(q) for q in np.random.SeedSequence(seed).spawn(len(injectors))]
    frames, faults, origin = [], [], []
    for k, s in enumerate(samples):
        for f, rng in zip(injectors, rngs):
            s, fault = f(k, s, rng)
            if fault is not None:
                faults.append(fault)
            if s is None:
                break
        if s is not None:
            frames.append(s)
            origin.append(k)
    return frames, faults, origin


def expected_counts(faults: Iterable[Fault]) -> Counter:
    """Per frame the strongest expectation, counted: ``outlier_frame`` and
    ``points_rejected`` (frames with one outlier point each)."""
    per_frame: dict[int, set] = {}
    for f in faults:
        per_frame.setdefault(f.index, set()).add(f.expect)
    out = Counter()
    for expects in per_frame.values():
        if "outlier_frame" in expects:
            out["outlier_frame"] += 1
        elif "points_rejected" in expects:
            out["points_rejected"] += 1
    return out


def fuzz_stream(frames, rng: np.random.Generator, length: int = 200):
    """``length`` frames: valid ones (in time order, from ``frames``, cycled with
    a growing time offset) mixed with every kind of bad frame."""
    n, P = frames[0].q.size, frames[0].uv_left.shape[0]
    period = frames[-1].t - frames[0].t + 1.0
    for k in range(length):
        s = frames[k % len(frames)]
        s = oc.Sample(s.t + period * (k // len(frames)), s.q, s.uv_left, s.uv_right)
        kind = rng.integers(14)
        t, q, uvl, uvr = s.t, s.q, s.uv_left, s.uv_right
        if kind == 0:
            yield rng.choice([None, "frame", 3.0, object()])
            continue
        if kind == 1:
            uvl = np.where(rng.random((P, 1)) < 0.5, np.nan, uvl)
        elif kind == 2:
            uvr = uvr + rng.standard_normal((P, 2)) * 10 ** rng.uniform(-4, 300)
        elif kind == 3:
            q = q + rng.standard_normal(n) * 10 ** rng.uniform(-3, 300)
        elif kind == 4:
            t = t - rng.uniform(0, 5)
        elif kind == 5:
            t = t + 10 ** rng.uniform(0, 300)
        elif kind == 6:
            uvl = rng.choice([np.inf, -np.inf, np.nan]) * np.ones((P, 2))
        elif kind == 7:
            q = rng.standard_normal(rng.integers(0, 2 * n))
        elif kind == 8:
            uvl, uvr = rng.uniform(-1, 1, (2, P, 2))
        elif kind == 9:
            uvl = rng.standard_normal((P + rng.integers(1, 3), 2))
        elif kind == 10:
            t = rng.choice([np.nan, np.inf, "now", None])
        yield oc.Sample(t, q, uvl, uvr)
