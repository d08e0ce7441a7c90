"""Exact propagation of the motion pattern over a time step, with its
Jacobian (the process model of the filters; the batch fit uses it from t = 0).

Motion block of the state (``MotionLayout``), base frame::

    [dphi(3), p(3), omega(3), omega_body(3)?, u(3), b_1(3) .. b_m(3)]

``dphi`` is the multiplicative attitude error (``R = Exp(dphi) R_ref``; its
slots hold 0 between updates), ``p`` the object-frame origin, ``u = p - c``
its lever from the rotation centre ``c``, ``b_i`` the translation polynomial
of the centre's path in absolute time. Over ``[t, t + dt]`` (eqs. (29)-(31),
(34)-(37); docs/model.md sections 5, 7, 10)::

    R' = Exp(omega dt) R Exp(omega_body dt)
    u' = Exp(omega dt) u
    p' = p + (Exp(omega dt) - I) u + sum_i b_i ((t + dt)^i - t^i)

``static`` keeps only ``[dphi, p]``; ``constant_precession`` adds ``omega_body``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from ..numerics.rotations import cross_into, exp_vector, left_jacobian_vector
from ..numerics.small_matrices import mm, mv

__all__ = ["MotionLayout", "MotionPoint", "propagate_state"]

@dataclass(frozen=True)
class MotionLayout:
    """Index layout and process model of one motion model (the layout is
    computed once: the filters read it several times per frame)."""

    model: str
    degree: int

    def __post_init__(self):
        if self.model == "static" and self.degree:
            object.__setattr__(self, "degree", 0)

    @cached_property
    def rotating(self) -> bool:
        return self.model != "static"

    @cached_property
    def precessing(self) -> bool:
        return self.model == "constant_precession"

    @cached_property
    def names(self) -> tuple[str, ...]:
        """One name per motion-state component."""
        out = [f"dphi_{c}" for c in "xyz"] + [f"p_{c}" for c in "xyz"]
        if self.rotating:
            out += [f"omega_{c}" for c in "xyz"]
            if self.precessing:
                out += [f"omega_body_{c}" for c in "xyz"]
            out += [f"u_{c}" for c in "xyz"]
            out += [f"b{i}_{c}" for i in range(1, self.degree + 1) for c in "xyz"]
        return tuple(out)

    @cached_property
    def dim(self) -> int:
        return len(self.names)

    def _slice(self, start, size=3):
        return slice(start, start + size)

    @cached_property
    def phi(self):
        return slice(0, 3)

    @cached_property
    def p(self):
        return slice(3, 6)

    @cached_property
    def omega(self):
        return slice(6, 9) if self.rotating else None

    @cached_property
    def omega_body(self):
        return slice(9, 12) if self.precessing else None

    @cached_property
    def u(self):
        if not self.rotating:
            return None
        return slice(12, 15) if self.precessing else slice(9, 12)

    def b(self, i: int) -> slice:
        """Slice of ``b_i``, i = 1..degree."""
        start = self.u.stop + 3 * (i - 1)
        return slice(start, start + 3)

    def propagate(self, R, x, t: float, dt: float):
        """``(R', x', F)``: the pose reference and motion state at ``t + dt``,
        and ``F = dx'/dx`` of the error state (dim x dim). ``dt`` may be negative."""
        return propagate_state(np.ascontiguousarray(R, dtype=float),
                               np.ascontiguousarray(x, dtype=float), float(t), float(dt),
                               bool(self.rotating), bool(self.precessing), int(self.degree))


@njit(cache=True, error_model="numpy", nogil=True)
def propagate_state(R, x, t, dt, rotating, precessing, degree):
    """:meth:`MotionLayout.propagate` of a layout with these flags, compiled
    (so a compiled caller propagates with it too): a static object stays,
    ``F = I``; the rotating models' process otherwise."""
    if not rotating:
        return R, x.copy(), np.eye(x.size)
    return _propagate(R, x, t, dt, precessing, degree)


@njit(cache=True, error_model="numpy", nogil=True)
def _put(F, row, col, M):
    """``F[row:row + 3, col:col + 3] = M`` (one small loop compiled once; slice
    assignments would each generate their own code)."""
    for r in range(3):
        for c in range(3):
            F[row + r, col + c] = M[r, c]


@njit(cache=True, error_model="numpy", nogil=True)
def _propagate(R, x, t, dt, precessing, degree):
    """The rotating models' process (module doc), compiled: dozens of
    small-array operations whose numpy dispatch would outweigh their
    arithmetic."""
    F = np.eye(x.size)
    xn = x.copy()
    Rd = exp_vector(x[6:9] * dt)
    Jl = left_jacobian_vector(x[6:9] * dt) * dt
    Rn = mm(Rd, R)
    u0 = 9
    if precessing:
        u0 = 12
        wb = x[9:12] * dt
        Rn = mm(Rn, exp_vector(wb))
        _put(F, 0, 9, mm(Rn, left_jacobian_vector(wb).T.copy()) * dt)
    u = x[u0:u0 + 3]
    un = mv(Rd, u)
    Rd_I = Rd - np.eye(3)
    dp = mv(Rd_I, u)
    for i in range(1, degree + 1):
        step = (t + dt) ** i - t ** i
        b = u0 + 3 * i
        for c in range(3):
            dp[c] += x[b + c] * step
            F[3 + c, b + c] = step
    for c in range(3):
        xn[u0 + c] = un[c]
        xn[3 + c] = x[3 + c] + dp[c]
    # lever = -[u' x] J_l: column c is J_l[:, c] x u'
    lever = np.empty((3, 3))
    for c in range(3):
        cross_into(Jl[:, c], un, lever[:, c])
    _put(F, 0, 0, Rd)
    _put(F, 0, 6, Jl)
    _put(F, u0, u0, Rd)
    _put(F, u0, 6, lever)
    _put(F, 3, u0, Rd_I)
    _put(F, 3, 6, lever)
    return Rn, xn, F


def motion_point(layout: MotionLayout, motion, t: float = 0.0):
    """The state ``(R, x)`` of an :class:`onlinecal.ObjectMotion` at time t."""
    R = motion.rotation(0.0).as_matrix()
    x = np.zeros(layout.dim)
    x[layout.p] = motion.position0
    if layout.rotating:
        x[layout.omega] = motion.omega
        if layout.precessing:
            x[layout.omega_body] = motion.omega_body
        x[layout.u] = motion.position0 - motion.centre0
        for i in range(1, layout.degree + 1):
            if i <= motion.translation_degree:
                x[layout.b(i)] = motion.translation[i - 1]
    if t == 0.0:
        return R, x
    R, x, _ = layout.propagate(R, x, 0.0, t)
    return R, x

@dataclass(frozen=True, eq=False)
class MotionPoint:
    """A motion state at time ``t``: attitude ``R`` and the motion vector ``x``
    (``MotionLayout`` order, attitude slots 0)."""

    t: float
    R: np.ndarray
    x: np.ndarray
