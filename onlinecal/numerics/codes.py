"""The status codes compiled kernels return (a kernel cannot raise or
return a string cheaply), one table for all of them, and the frame
rejection reason each stands for (``onlinecal.calibrator.REJECTION_REASONS``).

``OK``: nothing wrong. ``NON_FINITE``: a value the kernel read or made is
NaN or infinite. ``TOO_FEW_POINTS``: fewer than three points seen.
``BEHIND``: a seen point predicted at a depth <= 0. ``NOT_ALL_SEEN``: a
point not seen in every camera (a frame that cannot be triangulated as a
whole). ``POINT``: a point of the frame is beyond its gate; ``FRAME``: the
frame is.
"""

from __future__ import annotations

__all__ = ["BEHIND", "FRAME", "NON_FINITE", "NOT_ALL_SEEN", "OK", "POINT", "REASONS",
           "TOO_FEW_POINTS"]

OK, NON_FINITE, TOO_FEW_POINTS, BEHIND, NOT_ALL_SEEN, POINT, FRAME = range(7)

#: code -> the rejection reason of a frame with that status
REASONS = {NON_FINITE: "non_finite", TOO_FEW_POINTS: "too_few_points",
           BEHIND: "behind_camera", FRAME: "outlier_frame"}
