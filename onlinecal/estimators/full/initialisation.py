"""A starting point for the motion from the first few frames, sign-free
(docs/model.md section 10): the frames' poses through the nominal arm, the
angular velocity from their averaged relative rotations (never the -omega
local minimum; for precession, a least-squares split of each relative rate
into the space and body rates), then the rotation-centre lever and the translation
polynomial from a linear least-squares fit of the positions (the structure
of Kay's eq. (38))."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...model.dynamics import MotionLayout, MotionPoint
from ...numerics.finite import require_finite
from ...numerics.rotations import exp_so3, log_so3

__all__ = ["initial_motion"]


def initial_motion(layout: MotionLayout, poses: Sequence[np.ndarray], times) -> MotionPoint:
    """Motion state at the last frame's time, from the frames' object poses
    (4x4, base frame; their pose tests', ``frame_check.check_frame_pose``)
    at ``times``."""
    t = np.array(times)
    R0, p0 = poses[0][:3, :3], poses[0][:3, 3]
    x = np.zeros(layout.dim)
    x[layout.p] = p0
    if layout.rotating and len(poses) > 1:
        rel = [log_so3(b[:3, :3] @ a[:3, :3].T) / (tb - ta)
               for a, b, ta, tb in zip(poses, poses[1:], t, t[1:])]
        if layout.precessing:
            # each relative rate is omega + R_k omega_body to first order
            A = np.vstack([np.hstack([np.eye(3), T[:3, :3]]) for T in poses[:-1]])
            b = np.concatenate(rel)
            require_finite("initial_motion", A, b)
            sol = np.linalg.lstsq(A, b, rcond=1e-8)[0]
            w = sol[:3]
            x[layout.omega_body] = sol[3:]
        else:
            w = np.mean(rel, axis=0)
        x[layout.omega] = w
        dt = t[1:] - t[0]
        blocks = [exp_so3(w[None, :] * dt[:, None]) - np.eye(3)]
        blocks += [(t[1:] ** i - t[0] ** i)[:, None, None] * np.eye(3)
                   for i in range(1, layout.degree + 1)]
        A = np.concatenate(blocks, axis=2).reshape(-1, 3 * (1 + layout.degree))
        b = (np.array([T[:3, 3] for T in poses[1:]]) - p0).ravel()
        require_finite("initial_motion", A, b)
        sol = np.linalg.lstsq(A, b, rcond=1e-8)[0]
        x[layout.u] = sol[:3]
        for i in range(1, layout.degree + 1):
            x[layout.b(i)] = sol[3 * i:3 * i + 3]
    R, x, _ = layout.propagate(R0, x, t[0], t[-1] - t[0])
    return MotionPoint(t[-1], R, x)
