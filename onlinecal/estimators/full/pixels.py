"""The measurement rows of one frame of pixel cameras (``[[camera]]``
setups) for the full-information filter: every (camera, point) pair a
camera saw, through each camera's intrinsics and distortion
(:func:`onlinecal.model.measurement.predict_images`, docs/model.md section 10).

The stereo workspace (:mod:`.workspace`) packs a point's four coordinates,
seen in both cameras, in one compiled pass; here a point enters with each
camera that saw it, so a mono camera, or a point one camera of several
missed, still measures. The model is numpy: a frame of a few cameras costs
a fraction of a millisecond, far below a camera's frame interval.
"""

from __future__ import annotations

import numpy as np

from ...model.dynamics import MotionLayout
from ...model.measurement import predict_images
from ...model.parameters import ParameterSet
from ...model.sample import Sample
from ...model.setup import Setup
from .workspace import BEHIND, NON_FINITE, whitened

__all__ = ["PixelWorkspace"]


class PixelWorkspace:
    """Innovation and Jacobian rows of a frame of pixel cameras, with the
    contract of :meth:`.workspace.FrameWorkspace.innovation` over
    observations instead of points."""

    def __init__(self, setup: Setup, params: ParameterSet):
        self.setup, self.params = setup, params

    def innovation(self, R, p, q, errors, columns, s: Sample, use, offset, width):
        """``(y, H, seen, status)``: the rows of the (camera, point) pairs in
        ``use`` ((P,) or (C, P) bool) that ``s`` observed, ordered (camera,
        point, coordinate), each divided by its noise scale
        (``Sample.pixel_scale``: every row then has the noise ``sigma``);
        ``seen`` (C, P) marks them; H (2m, width) has
        the pose columns 0-5 and the errors' ``columns`` from ``offset`` (the
        joint angles those of ``s``'s time, :meth:`..ParameterSet.joints`);
        ``status`` 0, ``BEHIND`` or ``NON_FINITE``."""
        params = self.params
        robot = params.model(errors)
        q, rate = params.joints(s, errors)
        twist = params.jacobian(robot, q, errors, rate)[:, columns]
        pred = predict_images(robot, self.setup.rig, self.setup.object_points, R, p, q, twist)
        seen = s.observed() & use
        H = np.zeros((int(seen.sum()), 2, width))
        H[..., :6] = pred.H_pose[seen]
        H[..., offset:offset + columns.size] = pred.H_link[seen]
        scale = s.row_scale(seen)
        y = (s.pixels - pred.uv)[seen].ravel() / scale
        H = H.reshape(-1, width) / np.reshape(scale, (-1, 1))
        status = 0
        if not np.all(pred.depth[seen] > 0):
            status = BEHIND
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(H))):
            status = NON_FINITE
        return y, H, seen, status

    def fit_rows(self, layout: MotionLayout, R, x, t: float, s: Sample, errors, columns, use,
                 sigma: float, A, g):
        """:meth:`.workspace.FrameWorkspace.fit_rows` for pixel cameras: the
        motion propagated to ``s``, its rows (:meth:`innovation`) whitened by
        ``sigma`` into ``A``, ``g``."""
        Rk, xk, F = layout.propagate(R, x, t, s.t - t)
        y, H, _, _ = self.innovation(Rk, xk[layout.p], s.q, errors, columns, s, use, 6,
                                     6 + columns.size)
        return whitened(y, H, np.ascontiguousarray(F[:6, :]), sigma, A, g)
