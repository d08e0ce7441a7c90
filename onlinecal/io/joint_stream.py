"""A joint-angle stream at its own rate and time stamps, read at camera
frame times (docs/formats.md "onlinecal track"): the angles, velocities and
accelerations of the cubic Hermite interpolant through the stream's samples
with the velocities of its finite differences. Between samples of a smooth
path its error is of the fourth order in their interval (a linear
interpolant's is of the second, a hundredth of a milliradian between 50 Hz
samples of an arm accelerating at 1 rad/s^2: as large as the link errors
being estimated).

Any source of time-stamped joint states (a CSV, a bag's JointState
messages) builds a :class:`JointStream` and asks it for the frames' times.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..errors import LogError

__all__ = ["GAP", "JointStream", "read_csv", "read_joints_csv"]

#: an interval between joint samples longer than this many times their
#: median interval is a gap: nothing is interpolated across it
GAP = 5.0


@dataclass(frozen=True, eq=False)
class JointStream:
    """Joint angles ``q`` (M, n) at strictly increasing times ``t`` (M,), seconds."""

    t: np.ndarray
    q: np.ndarray
    where: str = "joint stream"

    def __post_init__(self):
        t, q = np.asarray(self.t, float), np.asarray(self.q, float)
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.size or t.size < 2:
            raise LogError(f"{self.where}: expected at least 2 samples of t (M,) and q (M, n), "
                           f"got shapes {list(t.shape)} and {list(q.shape)}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise LogError(f"{self.where}: times and angles must be finite numbers")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise LogError(f"{self.where}: times must increase strictly (sample {k + 1}: "
                           f"t = {t[k]!r} after {t[k - 1]!r})")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        # joint velocity at each stream sample: second-order central differences
        object.__setattr__(self, "_path", CubicHermiteSpline(t, q, np.gradient(q, t, axis=0),
                                                             axis=0, extrapolate=False))

    @property
    def n(self) -> int:
        return self.q.shape[1]

    def at(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qdot, qddot, inside)`` at ``times`` (N,): the interpolant's
        angles, velocities and accelerations (module doc); ``inside`` (N,)
        False (and q, qdot, qddot NaN) for a time outside the stream's span
        or inside a gap of it (``GAP``), where nothing can be interpolated."""
        times = np.asarray(times, float)
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        step = np.diff(self.t)
        gaps = np.flatnonzero(step > GAP * np.median(step))
        for g in gaps:
            inside &= ~((times > self.t[g]) & (times < self.t[g + 1]))
        out = [np.full((times.size, self.n), np.nan) for _ in range(3)]
        for order, values in enumerate(out):
            values[inside] = self._path(times[inside], order)
        return (*out, inside)


def read_joints_csv(path, n: int) -> JointStream:
    """``joints.csv``: header ``t,q1,...,qn``, one row per joint sample
    (seconds, radians); errors name the file, the line and the column."""
    columns = read_csv(path, ["t"] + [f"q{i}" for i in range(1, n + 1)])
    return JointStream(columns["t"], np.column_stack([columns[f"q{i}"]
                                                      for i in range(1, n + 1)]), str(path))


def read_csv(path, header: list[str], text: tuple = ()) -> dict:
    """The columns of a CSV file whose header is ``header``: name -> float
    array, or list of strings for the names in ``text``; errors name the
    file, the line and the column."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            lines = list(csv.reader(f))
    except FileNotFoundError:
        raise LogError(f"{path}: file not found") from None
    if not lines or [c.strip() for c in lines[0]] != header:
        raise LogError(f"{path}: expected the header {','.join(header)}, got "
                       f"{','.join(lines[0]) if lines else 'an empty file'}")
    rows = [row for row in lines[1:] if row]
    out = {}
    for c, name in enumerate(header):
        values = []
        for k, row in enumerate(rows):
            if len(row) != len(header):
                raise LogError(f"{path}: line {k + 2}: expected {len(header)} columns, "
                               f"got {len(row)}")
            cell = row[c].strip()
            if name in text:
                values.append(cell)
                continue
            try:
                values.append(float(cell))
            except ValueError:
                raise LogError(f"{path}: line {k + 2} column {name}: not a number "
                               f"({cell!r})") from None
        out[name] = values if name in text else np.array(values, dtype=float)
    return out
