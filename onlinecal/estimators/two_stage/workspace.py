"""The per-frame hot path of Kay's two-stage calibrator: the constant
description of arm, rig and object built once (pinocchio's Model/Data
split, as :class:`onlinecal.factors.stereo_workspace.FrameWorkspace` for the full
estimator), for the compiled kernels of :mod:`.kernels`.

No :class:`RobotModel` is built or validated per frame and no scipy
``Rotation`` is made: a frame's reconstruction and each measured attitude
(eqs. (16), (27)-(28)) are one kernel call here; the rows of eqs. (33) and
(38) are computed inside the stages' compiled steps
(:mod:`onlinecal.estimators.two_stage.rotation_stage`, ``translation_stage``) from
these arrays. The results are the reference functions' of
:mod:`onlinecal.estimators.two_stage.equations` (``tests/test_two_stage_workspace.py``).
"""

from __future__ import annotations

import numpy as np

from ...model.noise import NoiseModel, noise_of
from ...model.reconstruction import COLLINEAR_TOL
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.codes import BEHIND, NOT_ALL_SEEN
from .equations import Attitude, Frame, frame_of
from .kernels import arm_attitude, reconstruct

__all__ = ["TwoStageWorkspace"]


class TwoStageWorkspace:
    """Constant arrays of one :class:`onlinecal.Setup` for the kernels; holds
    no per-frame state (safe to share between the two stages). ``noise``,
    the image-noise model (None: the rig's own ``image_sigma``), sets every
    frame's reconstruction covariance: the two stages' measurement noise."""

    def __init__(self, setup: Setup, noise: NoiseModel | None = None):
        robot, rig = setup.robot, setup.rig
        self.setup, self.noise = setup, noise_of(setup, noise)
        self.parameters = robot.parameter_vector()
        self.mount = np.array(robot.mount)
        cams = np.stack([rig.left, rig.right])
        self.cam_axes = np.ascontiguousarray(np.swapaxes(cams[:, :3, :3], 1, 2))
        self.cam_centres = np.ascontiguousarray(cams[:, :3, 3])
        self.focal_length, self.sigma = float(rig.focal_length), self.noise.sigma
        self.points = np.array(setup.object_points, float)
        self.centroid = self.points.mean(axis=0)
        s = np.linalg.svd(self.points - self.centroid, compute_uv=False)
        self.full_view_ok = self.points.shape[0] >= 3 and s[1] > COLLINEAR_TOL * s[0]
        self.tau = float(setup.sample_interval)

    def frame(self, sample: Sample) -> Frame | str:
        """:func:`onlinecal.estimators.two_stage.equations.frame_of`; a frame with a point
        not seen by both cameras takes the reference path."""
        status = NOT_ALL_SEEN
        if self.full_view_ok:
            H, C, status = reconstruct(self.cam_axes, self.cam_centres, self.focal_length,
                                       self.sigma, self.points, sample.uv_left, sample.uv_right)
        if status == NOT_ALL_SEEN:
            return frame_of(self.setup, sample, self.noise)
        if status == BEHIND:
            return "behind_camera"
        return Frame(float(sample.t), np.asarray(sample.q, float), H, C)

    def attitude(self, frame: Frame, errors) -> Attitude:
        """:func:`.equations.attitude` of ``frame`` at link ``errors`` (4n)."""
        T, J, qm, A, Du = arm_attitude(self.parameters + errors, frame.q, self.mount,
                                       np.ascontiguousarray(frame.H[:3, :3]))
        return Attitude(qm, A, Du, T[:3, :3], T, J)
