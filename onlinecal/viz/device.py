"""A device log's calibration run as a Rerun recording (``calibrate --rrd``
of a pose or position log; docs/formats.md "The recording").

Beside what every recording plots (:class:`.recorder.RunRecorder`: the
estimates of the link errors and of the two device poses with their
``±2σ`` bands, the stage markers, the NIS), on the timelines ``sample``
and ``time``:

* ``world``: the arm drawn with the corrected kinematics, the sensor's
  pose (``world/sensor``), and the target where the frame measured it
  (``world/target/measured``, orange: the sensor's estimated pose times
  the measurement) and where the model predicts it
  (``world/target/predicted``, blue);
* ``residual/position`` (length unit) and, for poses,
  ``residual/rotation`` (deg): how far the measurement lies from the
  prediction of the estimate after the frame.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..factors.device import DeviceFactor
from ..model.devices import DeviceSetup
from ..numerics.rotations import invert
from .recorder import (
    DEG,
    MEASURED,
    PREDICTED,
    RunRecorder,
    _points,
    _series_style,
    _transforms,
    log_world,
    overview,
    parameter_views,
    run_layout,
)

__all__ = ["DeviceRecorder", "device_blueprint"]


def device_blueprint(kind: str, groups: tuple, ranges=None, scene=None) -> rrb.Blueprint:
    """The layout of a device log (:func:`.recorder.run_layout`): the arm,
    sensor and target over the NIS on the left, the parameter plots
    (``groups``, ``ranges`` as :func:`.recorder.parameter_views`) over the
    residuals on the right; ``scene``: (centre, size) to aim the 3-D view
    at."""
    legend = rrb.PlotLegend(visible=False)
    below = [rrb.TimeSeriesView(origin="residual/position",
                                name="measured − predicted position [length unit]",
                                plot_legend=legend)]
    if kind == "pose":
        below.append(rrb.TimeSeriesView(origin="residual/rotation",
                                        name="measured − predicted rotation [deg]",
                                        plot_legend=legend))
    view = overview("arm (corrected kinematics), sensor, target: measured (orange), "
                    "predicted (blue)", scene)
    return run_layout([view], parameter_views("estimate", ranges, groups), below)


class DeviceRecorder(RunRecorder):
    """Logs one calibration run of a device log to ``stream`` (module doc):
    :meth:`step` after every ``Calibrator.step``, :meth:`finish` at the end.
    A real log has no truth: the estimates are plotted with their band."""

    def __init__(self, setup: DeviceSetup, stream: rr.RecordingStream, *, every: int = 1,
                 flush_every: int = 25):
        self.setup = setup
        self._factor = DeviceFactor(setup)
        super().__init__(stream, self._factor.params.names, None, every, flush_every)
        reach = setup.robot.reach()
        self._targets: list[np.ndarray] = []
        log_world(stream, reach, 0.004 * reach)
        radius = 0.02 * reach
        stream.log("world/sensor", rr.TransformAxes3D(0.08 * reach), static=True)
        for name, colour in (("measured", MEASURED), ("predicted", PREDICTED)):
            stream.log(f"world/target/{name}",
                       rr.Points3D.from_fields(colors=[colour], radii=[radius]), static=True)
        stream.log("residual/position", _series_style(["distance"], MEASURED, 1.5),
                   static=True)
        if setup.kind == "pose":
            stream.log("residual/rotation", _series_style(["angle"], MEASURED, 1.5),
                       static=True)
        stream.send_blueprint(self._blueprint(False))

    def _blueprint(self, final: bool) -> rrb.Blueprint:
        scene = None
        if final and self._targets:     # between the base and the targets, sized by the arm
            scene = (0.5 * np.mean(self._targets, axis=0), 0.5 * self.setup.robot.reach())
        return device_blueprint(self.setup.kind, self._shown, self.ranges() if final else None,
                                scene)

    def _frame(self, k, t, sample, est, cal) -> None:
        """The arm, the sensor and the target (measured and predicted) at the
        estimate after the frame, and the residuals, for an accepted frame."""
        if not est.accepted:
            return
        f = self._factor
        e = cal.params.vector(est.link_errors)
        arm = cal.params.model(e)
        q = np.asarray(sample.q, float)
        F = arm.frames(q)
        W = f.world_pose(e)
        A, B = (F[-1], W) if self.setup.sensor == "flange" else (W, F[-1])
        Z = np.asarray(sample.z, float)
        measured = A @ Z if self.setup.kind == "pose" else A[:3, :3] @ Z + A[:3, 3]
        measured = measured[:3, 3] if measured.ndim == 2 else measured
        r = f.residual(Z[None], (invert(A) @ B)[None] if self.setup.kind == "pose"
                       else (invert(A) @ B)[None, :3, 3])[0]
        self._arm(k, t, F)
        self._put("world/sensor", k, t, A, _transforms)
        self._put("world/target/measured", k, t, measured[None], _points)
        self._put("world/target/predicted", k, t, B[None, :3, 3], _points)
        self._put("residual/position", k, t, float(np.linalg.norm(r[-3:])))
        if self.setup.kind == "pose":
            self._put("residual/rotation", k, t, float(np.linalg.norm(r[:3])) * DEG)
        self._targets.append(B[:3, 3])
