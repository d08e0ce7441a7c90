"""The work units of ``[filter] step_budget``, one table for every estimator.

A step's work is counted in units of one frame's relinearisation in a
window fit of the full-information filter (one compiled call:
propagation, kinematics, projection and the whitened normal equations,
:meth:`onlinecal.factors.stereo_workspace.FrameWorkspace.fit_rows`). Each
other piece of work that a step may do is charged what it costs against
that unit, on every built-in arm; a piece starts only when its units fit
in what the step has left (docs/model.md sections 6, 7 and 10, and
docs/performance.md "The whole run, frame 0 on", which has the command
that times every step against its budget).
"""

from __future__ import annotations

__all__ = [
    "BOTH_UNITS", "DEVICE_START_UNITS", "DEVICE_STEP_UNITS", "DROPS_UNITS", "GAUGE_UNITS",
    "ITERATION_UNITS", "JOINED_UNITS", "PHASE_UNITS", "POSE_TEST_UNITS", "RANK_FRAME_UNITS",
    "RANK_UNITS", "REFIT_START_UNITS", "REPLAY_UNITS", "ROTATION_UNITS", "ROW_UNITS",
    "SOLVE_UNITS", "STAGE_START_UNITS", "START_UNITS", "UPDATE_UNITS", "VERDICT_UNITS",
    "WHITEN_UNITS",
]

# -- the full-information filter's own step (:mod:`.full.filter`), charged
# before its window fit's share

#: a frame's pose test while the early window is buffered
#: (:mod:`onlinecal.factors.stereo_pose`)
POSE_TEST_UNITS = 7
#: a frame's compiled update (:func:`.ekf_kernels.gated_update`)
UPDATE_UNITS = 3
#: each iteration of an iterated update (numpy, :func:`.full.update.general_update`)
ITERATION_UNITS = 6
#: the start of a refit (its priors at the state now)
REFIT_START_UNITS = 4
#: the first fit's start (the motion from the buffered frames' poses, the priors)
START_UNITS = 6

# -- the pieces of a window fit besides its frames (:mod:`.full.window_fit`)

#: a frame of a pass with the rank test (its rows also folded into the
#: stacked Jacobian's triangular factor, :func:`.identifiability.fold_rows`)
RANK_FRAME_UNITS = 2
#: the rank test at that pass's end (a compiled Gram-Schmidt sweep of the factor)
RANK_UNITS = 11
#: the solve that ends a pass (the information matrix inverted)
SOLVE_UNITS = 6
#: the screening of an ended fit: the deletion diagnostics of
#: ``window_fit.SCREEN_FRAMES`` frames (one piece)
DROPS_UNITS = 5
#: the screening's verdict
VERDICT_UNITS = 3
#: a frame that joins the fit during its screening (its relinearisation and
#: its deletion drop)
JOINED_UNITS = 2

# -- the two-stage estimator (:mod:`.two_stage.filter`, :mod:`.two_stage.switch`)

#: stage 1's start (its rank test over the buffered frames, its EKF at the prior)
STAGE_START_UNITS = 18
#: a frame through stage 1
ROTATION_UNITS = 2
#: the switch: a frame's stage-2 rank rows
ROW_UNITS = 3
#: the switch: a frame replayed
REPLAY_UNITS = 2
#: the switch: a waiting frame through both stages
BOTH_UNITS = 4
#: the switch: the end of a phase (the rank test and the replay's start, the
#: second pass's start); a phase ends in a step with its units left, or at
#: the start of the next
PHASE_UNITS = 20

# -- the device filter (:mod:`.device.filter`), in its own unit: a fit's
# frames whitened once (one vectorised pass of the device factor over them,
# :func:`.device.fit.whiten`), a few times a frame's relinearisation above

#: a whitening of the fit's frames
WHITEN_UNITS = 1
#: the rank test of the whitened Jacobian
GAUGE_UNITS = 1
#: a fit's units in one step; at least ``DEVICE_START_UNITS``, or the
#: filter never starts (equal: the start runs in a step of its own)
DEVICE_STEP_UNITS = 6
#: the filter started from an ended fit: the information of its frames and
#: of those that arrived meanwhile (one pass of the factor over them, and
#: each frame's terms)
DEVICE_START_UNITS = 6
