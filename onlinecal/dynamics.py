"""Exact propagation of the motion pattern over a time step, with its
Jacobian (the process model of the filters; the batch fit uses it from t = 0).

Motion block of the state (``MotionLayout``), base frame::

    [dphi(3), p(3), omega(3), omega_body(3)?, u(3), b_1(3) .. b_m(3)]

``dphi`` is the multiplicative attitude error (``R = Exp(dphi) R_ref``; its
slots hold 0 between updates), ``p`` the object-frame origin, ``u = p - c``
its lever from the rotation centre ``c``, ``b_i`` the translation polynomial
of the centre's path in absolute time. Over ``[t, t + dt]`` (eqs. (29)-(31),
(34)-(37); MODEL.md sections 5, 7, 10)::

    R' = Exp(omega dt) R Exp(omega_body dt)
    u' = Exp(omega dt) u
    p' = p + (Exp(omega dt) - I) u + sum_i b_i ((t + dt)^i - t^i)

``static`` keeps only ``[dphi, p]``; ``constant_precession`` adds ``omega_body``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .rotations import exp_so3, left_jacobian, skew

__all__ = ["MotionLayout"]

_I3 = np.eye(3)
_I3.setflags(write=False)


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
        F = np.eye(self.dim)
        if not self.rotating:
            return R, x.copy(), F
        xn = x.copy()
        w = x[self.omega]
        Rd = exp_so3(w * dt)
        Jl = left_jacobian(w * dt) * dt
        Rn = Rd @ R
        if self.precessing:
            wb = x[self.omega_body]
            Rn = Rn @ exp_so3(wb * dt)
            F[self.phi, self.omega_body] = Rn @ left_jacobian(wb * dt).T * dt
        u = x[self.u]
        un = Rd @ u
        Rd_I = Rd - _I3
        dp = Rd_I @ u
        for i in range(1, self.degree + 1):
            step = (t + dt) ** i - t ** i
            dp = dp + x[self.b(i)] * step
            F[self.p, self.b(i)] = step * _I3
        xn[self.u], xn[self.p] = un, x[self.p] + dp
        lever = -skew(un) @ Jl
        F[self.phi, self.phi] = Rd
        F[self.phi, self.omega] = Jl
        F[self.u, self.u] = Rd
        F[self.u, self.omega] = lever
        F[self.p, self.u] = Rd_I
        F[self.p, self.omega] = lever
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
