"""A calibration run as a Rerun recording (docs/formats.md ``demo``, ``calibrate --rrd``).

What is logged, on the timelines ``sample`` (frame index) and ``time``
(s, the frames' stamps; the viewer's time panel shows it):

* ``links/<group>/<name>/error``: estimate minus truth (in the calibrator's
  gauge) of every identifiable link parameter, degrees for theta/alpha and
  the robot's length unit for a/d; without a truth ``.../estimate`` instead;
* ``links/<group>/<name>/band``: ``±2σ`` of the filter around 0 (around the
  estimate without a truth); ``links/<group>/<name>/crlb``: ``±2`` Cramér-Rao
  standard deviations where computed (:meth:`Recorder.log_bound`);
* ``links/<group>/stage`` and ``nis/stage``: a marker at every estimator-stage switch;
  ``links/<group>/change`` and ``nis/change``: one at every change the
  estimator declares (``est.change``), its parameter, jump and 1-sigma in
  the ``changes`` text log;
* a changing arm (:attr:`RunRecorder.truth_change` set each frame):
  ``links/<group>/<name>/error`` is then the estimate minus the truth at
  the start, its band around it, and ``links/<group>/<name>/truth`` the
  truth's own change since the start: the estimate follows the moving
  truth when the truth's line stays inside its band;
* ``time_offset/estimate`` and ``time_offset/band`` (ms): the camera-to-joint
  time offset and its ``±2σ``, when it is estimated;
* ``motion/omega`` (deg/s) and ``motion/velocity`` (length unit/s, ``b_1``),
  estimate and truth; ``nis/nis`` per frame against ``nis/band``, its
  two-sided 95% chi-square band at the frame's degrees of freedom;
* ``world``: the arm drawn with the corrected kinematics, the rig frame with
  its cameras as pinhole frusta, the feature points triangulated from the
  images of a ``[stereo]`` rig (measured) and those of the motion estimate
  (predicted), and the estimated object centroid's trajectory.
* active poses (:meth:`RunRecorder.log_suggestion`, each frame a
  ``Calibrator.suggest`` pick): ``world/active/candidates`` and
  ``world/active/chosen``, the candidates' tool positions and the chosen
  one's (corrected kinematics); ``active/gain`` (nats) of the pick; and
  ``active/ratio/<name>``, the 1-sigma the frame reached over the one the
  pick predicted for it (1: the prediction held).

Cost: every row is buffered and sent in columns (``rr.send_columns``) every
``flush_every`` recorded frames (a single frame's rows, as a paced live
stream flushes them, are logged one by one, which costs less than a column
batch of one row), so a step costs list appends and one
frame's geometry; ``every`` decimates whole frames. The plots' y ranges and
the 3-D views' aim are known only at the end: :meth:`Recorder.finish` sends
the blueprint again with them. ``benchmarks.visualisation`` measures the
per-step overhead.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from functools import partial
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.stats import chi2

from ..errors import OnlinecalError
from ..model.devices import DeviceSetup
from ..model.dynamics import MotionLayout
from ..model.kinematics import MOUNT_PARAMETERS, PARAMETER_GROUPS
from ..model.parameters import WORLD_PARAMETERS
from ..model.setup import Setup

__all__ = ["Recorder", "RunRecorder", "blueprint", "group_of", "log_world", "open_recording",
           "overview", "parameter_views", "recorder_for", "run_layout", "spawn_viewer",
           "viewer_url"]

DEG = 180.0 / np.pi
LABEL = {"theta": "θ", "alpha": "α", "a": "a", "d": "d", "mount_rotation": "mount δ",
         "mount_translation": "mount d", "world_rotation": "world δ",
         "world_translation": "world d"}
#: the hand-eye's two groups (a device's pose on the flange), plotted once
#: an estimate of them arrives; a device's pose in the world likewise
MOUNT_GROUPS = ("mount_rotation", "mount_translation")
WORLD_GROUPS = ("world_rotation", "world_translation")
ANGLE_GROUPS = ("theta", "alpha", "mount_rotation", "world_rotation")
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
BOUND_COLOUR = (0, 0, 0)
MEASURED, PREDICTED, ARM = (255, 140, 0), (30, 110, 255), (120, 120, 120)
CHOSEN = (220, 20, 60)
CHANGE_COLOUR = (200, 0, 200)
TRAJECTORY_POINTS = 256     # the centroid path is re-sent subsampled to this many points
VIEWER_PORT = 9876


def group_of(name: str) -> str:
    """``theta2`` -> ``theta``, ``mount_ry`` -> ``mount_rotation``,
    ``world_x`` -> ``world_translation``: the plot group of an estimated
    parameter's name."""
    if name in MOUNT_PARAMETERS:
        return MOUNT_GROUPS[0] if name.startswith("mount_r") else MOUNT_GROUPS[1]
    if name in WORLD_PARAMETERS:
        return WORLD_GROUPS[0] if name.startswith("world_r") else WORLD_GROUPS[1]
    return name.rstrip("0123456789")


def _scale(group: str) -> float:
    return DEG if group in ANGLE_GROUPS else 1.0


def _unit(group: str) -> str:
    return "deg" if group in ANGLE_GROUPS else "length unit"


#: what a parameter plot shows (:func:`parameter_views`' ``values``)
VALUES = {"error": "error: estimate − truth", "estimate": "estimate",
          "moving": "estimate − truth at the start, truth's change (black)"}


def parameter_views(values: str, ranges: Mapping[str, tuple] | None, groups: tuple) -> list:
    """One plot per parameter group: its errors (``values`` "error"), its
    estimates (without a truth: "estimate") or, on a changing arm, its
    estimates and truth from the truth at the start ("moving"), with
    ``±2σ`` bands and ``±2`` Cramér-Rao standard deviations; ``ranges``:
    group -> (low, high) of its plot (absent: fit the data)."""
    what = VALUES[values]
    ranges = ranges or {}
    return [rrb.TimeSeriesView(
        origin=f"links/{g}", name=f"{LABEL[g]} [{_unit(g)}] {what}, ±2σ, ±2·CRLB (black)",
        # bottom left, where the first frames run off the plot
        plot_legend=rrb.PlotLegend(corner="LeftBottom"),
        axis_y=rrb.ScalarAxis(range=ranges[g]) if g in ranges else None)
        for g in groups]


def overview(name: str, scene: tuple | None) -> rrb.Spatial3DView:
    """The 3-D view of the base frame; ``scene``: (centre, size) to aim it at."""
    return rrb.Spatial3DView(
        origin="world", name=name,
        eye_controls=None if scene is None else rrb.EyeControls3D(
            position=np.asarray(scene[0]) + scene[1] * np.array([0.9, -1.2, 0.8]),
            look_target=scene[0], eye_up=[0.0, 0.0, 1.0]))


def run_layout(views3d: list, plots: list, below: list) -> rrb.Blueprint:
    """The 3-D ``views3d`` side by side over the NIS on the left, the
    parameter ``plots`` over the ``below`` ones on the right; the time panel
    shows the ``time`` timeline (the frames' own seconds, so the viewer
    plays the run back at its pace) and its cursor follows the newest frame."""
    left = rrb.Vertical(
        rrb.Horizontal(*views3d, column_shares=[3, 2][:len(views3d)]),
        rrb.TimeSeriesView(origin="nis", name="NIS per frame, 95% chi-square band",
                           plot_legend=rrb.PlotLegend(visible=False)),
        row_shares=[3, 2])
    right = rrb.Vertical(rrb.Grid(*plots, grid_columns=2), rrb.Horizontal(*below),
                         row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]),
                         rrb.TimePanel(timeline="time", state="collapsed"),
                         collapse_panels=True)


def blueprint(values: str = "error", ranges: Mapping[str, tuple] | None = None,
              depth: float | None = None, scene: tuple | None = None,
              groups: tuple = PARAMETER_GROUPS, time_offset: bool = False,
              active: bool = False) -> rrb.Blueprint:
    """The layout of a camera log (:func:`run_layout`): the 3-D scene, a
    close-up of the object and NIS on the left, the link-parameter plots
    and the motion on the right.

    ``values``: what the parameter plots show (:func:`parameter_views`);
    ``ranges``: group -> (low, high) of its plot (absent: fit the data);
    ``depth``: the object's distance from the rig, to aim the close-up at it;
    ``scene``: (centre, size) of the 3-D scene in the base frame, to aim the
    overview at it; ``groups``: the parameter plots (the mount's join the
    links' when it is estimated); ``time_offset``: a plot of the estimated
    camera-to-joint time offset joins the motion's; ``active``: so do the
    active poses' gain and reached / predicted 1-sigma."""
    corner = rrb.PlotLegend(corner="RightTop")
    motion = [rrb.TimeSeriesView(origin="motion/omega", name="ω [deg/s] estimate, truth",
                                 plot_legend=corner),
              rrb.TimeSeriesView(origin="motion/velocity",
                                 name="velocity b₁ [length unit/s] estimate, truth",
                                 plot_legend=corner)]
    if time_offset:
        motion.append(rrb.TimeSeriesView(origin="time_offset",
                                         name="time offset [ms] estimate, ±2σ",
                                         plot_legend=rrb.PlotLegend(visible=False)))
    if active:
        motion += [rrb.TimeSeriesView(origin="active/gain", name="pick's gain [nats]",
                                      plot_legend=rrb.PlotLegend(visible=False)),
                   rrb.TimeSeriesView(origin="active/ratio",
                                      name="1-sigma reached / predicted by the pick",
                                      plot_legend=corner)]
    closeup = rrb.Spatial3DView(
        origin="world/rig", contents=["world/rig/**", "world/object/**"],
        name="object: measured (orange), predicted (blue)",
        eye_controls=None if depth is None else rrb.EyeControls3D(
            position=[0.0, -0.5 * depth, -0.4 * depth], look_target=[0.0, 0.0, depth],
            eye_up=[0.0, -1.0, 0.0]))
    return run_layout([overview("arm (corrected kinematics), rig, object", scene), closeup],
                      parameter_views(values, ranges, groups), motion)


def _listening(port: int, host: str = "127.0.0.1") -> bool:
    try:
        socket.create_connection((host, port), timeout=2.0).close()
    except OSError:
        return False
    return True


def spawn_viewer(port: int = VIEWER_PORT, timeout: float = 30.0) -> str:
    """Start the native Rerun viewer listening on 127.0.0.1 (``rr.spawn`` binds
    0.0.0.0) unless one already listens there; returns its gRPC url."""
    if not _listening(port):
        exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
        if exe is None:
            raise OnlinecalError("--spawn: the `rerun` viewer is not on PATH "
                                 "(it comes with rerun-sdk)")
        viewer = subprocess.Popen(
            [exe, "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "RERUN_APP_ONLY": "true"})
        t0 = time.monotonic()
        while not _listening(port):
            if viewer.poll() is not None:
                raise OnlinecalError(f"--spawn: the Rerun viewer exited at start (status "
                                     f"{viewer.returncode}; is there a display?); write a "
                                     "recording with --rrd instead")
            if time.monotonic() - t0 > timeout:
                raise OnlinecalError(f"--spawn: the Rerun viewer did not start listening on "
                                     f"127.0.0.1:{port} within {timeout:g} s")
            time.sleep(0.1)
    return f"rerun+http://127.0.0.1:{port}/proxy"


def viewer_url(address: str | None = None) -> str:
    """The gRPC url of a Rerun viewer already running at ``address``: a port
    (on 127.0.0.1), ``HOST:PORT`` or a ``rerun://``, ``rerun+http://`` or
    ``rerun+https://`` url ending in ``/proxy`` (None: the viewer's default,
    127.0.0.1:9876). Raises a one-line error when nothing listens there: the
    SDK would otherwise buffer the whole run for a viewer that never comes."""
    address = address or str(VIEWER_PORT)
    url = address if "://" in address else (
        f"rerun+http://127.0.0.1:{address}/proxy" if address.isdigit()
        else f"rerun+http://{address}/proxy")
    scheme, _, rest = url.partition("://")
    host, _, port = rest.split("/", 1)[0].rpartition(":")
    if scheme not in ("rerun", "rerun+http", "rerun+https") or not url.endswith("/proxy") \
            or not port.isdigit() or not host:
        raise OnlinecalError(f"--connect {address}: expected PORT, HOST:PORT or a "
                             "rerun+http://HOST:PORT/proxy url")
    if not _listening(int(port), host.strip("[]")):
        raise OnlinecalError(f"--connect {address}: no Rerun viewer listens on {host}:{port} "
                             "(start one with `rerun`, or use --spawn)")
    return url


def open_recording(rrd=None, spawn: bool = False, app_id: str = "onlinecal",
                   with_truth: bool = True, connect: str | None = None) -> rr.RecordingStream:
    """A recording stream writing ``rrd`` and/or streaming to a viewer: one
    it starts (``spawn``) or one already running at the gRPC url
    ``connect`` (:func:`viewer_url`)."""
    rec = rr.RecordingStream(app_id)
    bp = blueprint("error" if with_truth else "estimate")
    if rrd is not None:
        rec.save(rrd, default_blueprint=bp)
    if spawn or connect is not None:
        rec.connect_grpc(connect or spawn_viewer(), default_blueprint=bp)
    return rec


def recorder_for(setup, stream: rr.RecordingStream, every: int = 1) -> RunRecorder:
    """The recorder of a real log of ``setup``: :class:`Recorder` for
    cameras, :class:`onlinecal.viz.device.DeviceRecorder` for a device."""
    from .device import DeviceRecorder

    if isinstance(setup, DeviceSetup):
        return DeviceRecorder(setup, stream, every=every)
    return Recorder(setup, stream, every=every)


def _labelled(x: float) -> float:
    """``x`` if its mantissa is at most 3, else the next power of ten."""
    if not x > 0:
        return 1.0
    k = np.floor(np.log10(x))
    return float(x if x / 10 ** k <= 3 else 10 ** (k + 1))


def _series_style(names, colour, width):
    return rr.SeriesLines(names=names, colors=[colour] * len(names), widths=[width] * len(names))


def _scalars(rows):
    values = np.asarray(rows, float)
    cols = rr.Scalars.columns(scalars=values.ravel())
    return cols.partition([values.shape[1]] * values.shape[0]) if values.ndim == 2 else cols


def _points(rows):
    return rr.Points3D.columns(positions=np.concatenate(rows)).partition([len(r) for r in rows])


def _strips(rows):
    """Each row a list of strips (each an (m, 3) array)."""
    return rr.LineStrips3D.columns(strips=[s for r in rows for s in r]).partition(
        [len(r) for r in rows])


def _transforms(rows):
    T = np.asarray(rows)
    return rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3])


#: one row as its archetype, per column kind: a single frame's row is
#: logged (``rr.log``: a column batch of one row costs more, its columns
#: built and sent for a single value each)
ROW = {_scalars: lambda v: rr.Scalars(np.atleast_1d(np.asarray(v, float))),
       _points: rr.Points3D,
       _strips: rr.LineStrips3D,
       _transforms: lambda T: rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])}


def log_world(rec: rr.RecordingStream, reach: float, radius: float) -> None:
    """The 3-D scene's statics: z up, the base's axes and the arm's style
    (lines of ``radius``, joints twice as thick)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/base", rr.TransformAxes3D(0.1 * reach), static=True)
    rec.log("world/arm", rr.LineStrips3D.from_fields(colors=[ARM], radii=[radius]), static=True)
    rec.log("world/arm/joints", rr.Points3D.from_fields(colors=[ARM], radii=[2 * radius]),
            static=True)


class RunRecorder:
    """What every recording of a run holds (module doc): the estimated
    parameters' series and bands, the stage markers and the NIS, buffered
    and sent in columns. :class:`Recorder` (camera logs) and
    :class:`onlinecal.viz.device.DeviceRecorder` (device logs) add their
    scene (:meth:`_frame`) and layout (:meth:`_blueprint`).

    ``names``: the estimated parameters that may be plotted; ``truth``:
    name -> true error in the calibrator's gauge, or None for a real log
    (then estimates are plotted).
    """

    def __init__(self, stream: rr.RecordingStream, names, truth: Mapping[str, float] | None,
                 every: int, flush_every: int):
        if every < 1 or flush_every < 1:
            raise OnlinecalError(f"visualisation: every ({every}) and flush_every "
                                 f"({flush_every}) must be >= 1")
        self.rec, self.truth = stream, truth
        #: name -> the truth's change since the start on a changing arm (module doc)
        self.truth_change: Mapping[str, float] | None = None
        self.every, self.flush_every = every, flush_every
        self._groups = {n: group_of(n) for n in names}
        self._shown = PARAMETER_GROUPS      # plot groups in the layout so far
        groups = dict.fromkeys(self._groups.values())
        within = {g: [n for n in names if self._groups[n] == g] for g in groups}
        self._colour = {n: PALETTE[within[self._groups[n]].index(n) % len(PALETTE)]
                        for n in names}
        self._rows: dict[str, tuple[list, list, list]] = {}
        self._columns: dict[str, object] = {}
        self._styled: set[str] = set()
        self._last: dict[str, tuple[float, float]] = {}
        self._stage = None
        self._pending = 0
        self._nis_band: dict[int, tuple[float, float]] = {}
        self._predicted: tuple[int, Mapping] | None = None     # (frame, name -> 1-sigma)
        self._active = False                # the active poses' plots in the layout
        self.logged = 0
        marker = rr.SeriesPoints(names=["stage switch"], colors=[BOUND_COLOUR],
                                 markers=["diamond"], marker_sizes=[6.0])
        change = rr.SeriesPoints(names=["change declared"], colors=[CHANGE_COLOUR],
                                 markers=["cross"], marker_sizes=[8.0])
        for path in [f"links/{g}/stage" for g in groups] + ["nis/stage"]:
            stream.log(path, marker, static=True)
        for path in [f"links/{g}/change" for g in groups] + ["nis/change"]:
            stream.log(path, change, static=True)
        stream.log("nis/nis", _series_style(["NIS"], PALETTE[0], 1.5), static=True)
        stream.log("nis/band", _series_style(["95% band low", "95% band high"], BOUND_COLOUR,
                                             1.0), static=True)

    # -- buffering -------------------------------------------------------------

    def _style(self, path, make):
        """Log ``make()`` statically at ``path`` once (built only then)."""
        if path not in self._styled:
            self.rec.log(path, make(), static=True)
            self._styled.add(path)

    def _put(self, path, k, t, value, columns=_scalars):
        """Buffer one row of ``path``; ``columns`` turns the rows into columns."""
        if path not in self._rows:
            self._rows[path] = ([], [], [])
            self._columns[path] = columns
        ks, ts, vs = self._rows[path]
        ks.append(k)
        ts.append(t)
        vs.append(value)

    def flush(self):
        """Send the buffered rows, one column batch per entity (one row:
        logged as its archetype, ``ROW``)."""
        for path, (ks, ts, vs) in self._rows.items():
            if not ks:
                continue
            if len(ks) == 1:
                self.rec.set_time("sample", sequence=ks[0])
                self.rec.set_time("time", duration=ts[0])
                self.rec.log(path, ROW[self._columns[path]](vs[0]))
            else:
                self.rec.send_columns(path, indexes=[rr.TimeColumn("sample", sequence=ks),
                                                     rr.TimeColumn("time", duration=ts)],
                                      columns=self._columns[path](vs))
            ks.clear()
            ts.clear()
            vs.clear()
        self._flushed()
        self._pending = 0

    def _flushed(self) -> None:
        """What a recording sends after its buffered rows (nothing here)."""

    # -- what is logged -------------------------------------------------------

    def _nis_bounds(self, dof: int) -> tuple[float, float]:
        if dof not in self._nis_band:
            self._nis_band[dof] = tuple(chi2.ppf([0.025, 0.975], dof).tolist())
        return self._nis_band[dof]

    @property
    def _values(self) -> str:
        """What the parameter plots show (:func:`parameter_views`)."""
        if self.truth is None:
            return "estimate"
        return "error" if self.truth_change is None else "moving"

    def _blueprint(self, final: bool) -> rrb.Blueprint:
        """The layout with the plots shown so far; ``final``: with what is
        known only at the end (the plots' ranges, the views' aim)."""
        raise NotImplementedError

    def _links(self, k, t, est):
        truth, values = self.truth, self._values
        kind = "estimate" if truth is None else "error"
        for name, ident in est.identifiable.items():
            s = est.link_std[name]
            if not ident or s is None or name not in self._groups:   # pinned, no covariance
                continue
            g = self._groups[name]
            if g not in self._shown:        # the mount, estimated: its plots join the layout
                self._shown += (g,)
                self.rec.send_blueprint(self._blueprint(False))
            c = _scale(g)
            value = (est.link_errors[name] - (0.0 if truth is None else truth[name])) * c
            mid = 0.0 if values == "error" else value
            base = f"links/{g}/{name}"
            colour = self._colour[name]
            self._style(f"{base}/{kind}", partial(_series_style, [name], colour, 2.0))
            self._style(f"{base}/band", partial(_series_style, [name] * 2, colour, 1.0))
            self._put(f"{base}/{kind}", k, t, value)
            if values == "moving":
                self._style(f"{base}/truth", partial(_series_style, [f"{name} truth"],
                                                     BOUND_COLOUR, 1.5))
                self._put(f"{base}/truth", k, t, self.truth_change.get(name, 0.0) * c)
            self._put(f"{base}/band", k, t, (mid + 2 * s * c, mid - 2 * s * c))
            self._last[name] = (mid, 2 * s * c)

    def _frame(self, k, t, sample, est, cal) -> None:
        """Buffer what a recording shows of frame ``k`` beside the plots."""
        raise NotImplementedError

    def _arm(self, k, t, F) -> None:
        """Buffer the arm drawn through its frames ``F`` (n + 2, 4, 4), base
        first (:func:`log_world` styles it)."""
        self._put("world/arm", k, t, [F[:, :3, 3]], _strips)
        self._put("world/arm/joints", k, t, F[1:-1, :3, 3], _points)

    def log_suggestion(self, k: int, t: float, candidates, suggestion, robot) -> None:
        """The ``suggestion`` (``Calibrator.suggest`` over the joint
        configurations ``candidates`` (K, n)) that chose frame ``k`` (time
        ``t``): the candidates' and the pick's tool positions through
        ``robot``, its gain, and its predicted 1-sigma, which :meth:`step`
        of frame ``k`` divides the reached 1-sigma by."""
        if k % self.every or not suggestion.indices.size:
            return
        if not self._active:                # the active plots join the layout
            self._active = True
            self._style("world/active/candidates", lambda: rr.Points3D.from_fields(
                colors=[ARM], radii=[0.005 * robot.reach()]))
            self._style("world/active/chosen", lambda: rr.Points3D.from_fields(
                colors=[CHOSEN], radii=[0.015 * robot.reach()]))
            self._style("active/gain", partial(_series_style, ["gain"], CHOSEN, 2.0))
            self.rec.send_blueprint(self._blueprint(False))
        tool = robot.fk(np.asarray(candidates, float))[:, :3, 3]
        self._put("world/active/candidates", k, t, tool, _points)
        self._put("world/active/chosen", k, t, tool[suggestion.indices[:1]], _points)
        self._put("active/gain", k, t, float(suggestion.gain[0]))
        self._predicted = (k, suggestion.predicted_std)

    def _reached(self, k, t, est) -> None:
        """``active/ratio/<name>``: frame k's 1-sigma over its pick's prediction."""
        if self._predicted is None or self._predicted[0] != k or not est.accepted:
            return
        for name, predicted in self._predicted[1].items():
            reached = est.link_std.get(name)
            if reached is None or name not in self._colour:
                continue
            path = f"active/ratio/{name}"
            self._style(path, partial(_series_style, [name], self._colour[name], 1.5))
            self._put(path, k, t, reached / predicted)

    def step(self, k: int, sample, est, cal) -> None:
        """Record frame ``k`` (its sample, the calibrator's estimate after it,
        the calibrator) unless decimated away."""
        if k % self.every:
            return
        t = float(sample.t)
        self._reached(k, t, est)
        if est.stage != self._stage:
            if self._stage is not None:
                for g in self._shown:
                    self._put(f"links/{g}/stage", k, t, 0.0)
                self._put("nis/stage", k, t, 0.0)
            self._stage = est.stage
        if est.change is not None:
            self._change(k, t, est.change)
        self._links(k, t, est)
        self._frame(k, t, sample, est, cal)
        if est.nis is not None:
            self._put("nis/nis", k, t, est.nis)
            self._put("nis/band", k, t, self._nis_bounds(est.nis_dof))
        self.logged += 1
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def _change(self, k, t, change: Mapping) -> None:
        """A marker on the changed parameters' plots and the NIS, and a line
        in the ``changes`` text log, for a declared change (``est.change``)."""
        self.rec.set_time("sample", sequence=k)
        self.rec.set_time("time", duration=t)
        for name in change["parameters"]:
            g = group_of(name)
            if g in self._shown:
                self._put(f"links/{g}/change", k, t, 0.0)
            c = _scale(g)
            self.rec.log("changes", rr.TextLog(
                f"{name} changed by {change['size'][name] * c:.4g} ± "
                f"{change['std'][name] * c:.2g} {_unit(g)} from frame {change['frame']}",
                level="WARN"))
        self._put("nis/change", k, t, 0.0)

    def log_bound(self, ks, ts, bound: Mapping) -> None:
        """``±2`` Cramér-Rao standard deviations per parameter at frames ``ks``
        (times ``ts``): ``bound`` name -> array (NaN: not determined yet)."""
        for name, sd in bound.items():
            if sd is None:
                continue
            g = self._groups[name]
            c = 2 * _scale(g)
            path = f"links/{g}/{name}/crlb"
            self._style(path, partial(_series_style, ["±2·CRLB"] * 2, BOUND_COLOUR, 1.0))
            for k, t, s in zip(ks, ts, np.asarray(sd, float)):
                if np.isfinite(s):
                    self._put(path, int(k), float(t), (c * s, -c * s))
        self.flush()

    def ranges(self, widen: float = 4.0) -> dict:
        """Per group a y range about ``widen`` times the final ``±2σ`` band
        (around the final estimates without a truth): the filter's funnel
        fills the plot; the first frames, whose band is wider, run off its
        edges. The margin is rounded up to ``m 10^k``, ``m <= 3``, so that the
        viewer, which labels multiples of ``10^k`` only, labels the axis."""
        out = {}
        for g in self._shown:
            last = [v for n, v in self._last.items() if self._groups[n] == g]
            if last:
                mid, half = np.array(last).T
                margin = _labelled(widen * half.max())
                out[g] = (float(np.min(mid) - margin), float(np.max(mid) + margin))
        return out

    def finish(self) -> None:
        """Send what is still buffered, then the layout again with what is
        known only now (:meth:`ranges`, the views' aim)."""
        self.flush()
        self.rec.send_blueprint(self._blueprint(True))


class Recorder(RunRecorder):
    """Logs one calibration run of a camera log to ``stream`` (an
    ``rr.RecordingStream``).

    ``truth``: name -> true link error in the calibrator's gauge, or None for
    a real log (then estimates are plotted); ``true_motion``: ``omega`` and
    ``translation`` in the calibrator's frame (truth.toml ``[motion]``), or
    None. Call :meth:`step` after every ``Calibrator.step`` and
    :meth:`finish` at the end. Every row is buffered and sent in columns
    every ``flush_every`` recorded frames, so a step costs list appends and
    the geometry of one frame.
    """

    def __init__(self, setup: Setup, stream: rr.RecordingStream, *,
                 truth: Mapping[str, float] | None = None, true_motion: Mapping | None = None,
                 every: int = 1, flush_every: int = 25):
        super().__init__(stream, setup.robot.parameter_names + MOUNT_PARAMETERS, truth, every,
                         flush_every)
        self.setup = setup
        self._pixels = setup.rig.in_pixels
        self.true_motion = true_motion
        self._time_offset = False           # the time offset's plot in the layout
        self._centroids: list[np.ndarray] = []
        self._depth = None
        self._layout = MotionLayout(setup.motion_model, setup.translation_degree)
        self._radius = 0.004 * setup.robot.reach()
        self._point_radius = 0.06 * float(np.ptp(setup.object_points, axis=0).max())
        self._log_static()

    def _flushed(self) -> None:
        self._log_trajectory()

    def _blueprint(self, final: bool) -> rrb.Blueprint:
        if not final:
            return blueprint(self._values, groups=self._shown,
                             time_offset=self._time_offset, active=self._active)
        scene = None
        if self._centroids:     # between the base and the object, sized by the arm
            scene = (0.5 * self._centroids[-1][2], 0.4 * self.setup.robot.reach())
        return blueprint(self._values, self.ranges(), self._depth, scene,
                         self._shown, self._time_offset, self._active)

    # -- what is logged -------------------------------------------------------

    def _cameras(self) -> list:
        """``(name, pose in the rig frame)`` of every camera."""
        rig = self.setup.rig
        if self._pixels:
            return [(c.name, c.pose) for c in rig.cameras]
        return [("left", rig.left), ("right", rig.right)]

    def _log_static(self):
        rec = self.rec
        cameras = self._cameras()
        for name, T in cameras:
            rec.log(f"world/rig/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                    static=True)
        centres = np.array([T[:3, 3] for _, T in cameras])
        spread = float(np.ptp(centres, axis=0).max()) or 0.05 * self.setup.robot.reach()
        if len(cameras) > 1:
            rec.log("world/rig/baseline", rr.LineStrips3D([centres], colors=[ARM]), static=True)
        log_world(rec, self.setup.robot.reach(), self._radius)
        rec.log("world/rig", rr.TransformAxes3D(0.5 * spread), static=True)
        rec.log("time_offset/estimate", _series_style(["time offset"], PALETTE[0], 2.0),
                static=True)
        rec.log("time_offset/band", _series_style(["+2 sigma", "-2 sigma"], PALETTE[0], 1.0),
                static=True)
        pr = self._point_radius
        for path, style in (
                ("world/rig/measured", rr.Points3D.from_fields(colors=[MEASURED], radii=[pr])),
                ("world/object/predicted", rr.Points3D.from_fields(colors=[PREDICTED],
                                                                   radii=[pr])),
                ("world/object/predicted/edges", rr.LineStrips3D.from_fields(
                    colors=[PREDICTED], radii=[0.2 * pr])),
                ("world/object/trajectory", rr.LineStrips3D.from_fields(
                    colors=[PREDICTED], radii=[0.2 * pr]))):
            rec.log(path, style, static=True)
        for kind, colours, width in (("estimate", list(PALETTE[:3]), 3.0),
                                     ("truth", [BOUND_COLOUR] * 3, 1.0)):
            for path, label in (("omega", "ω"), ("velocity", "b₁")):
                names = [f"{label}{c}" for c in "xyz"] if kind == "estimate" else ["truth"] * 3
                rec.log(f"motion/{path}/{kind}", rr.SeriesLines(
                    names=names, colors=colours, widths=[width] * 3), static=True)

    def _log_frustum(self, depth: float):
        if self._pixels:
            for c in self.setup.rig.cameras:
                self.rec.log(f"world/rig/{c.name}", rr.Pinhole(
                    focal_length=[c.fx, c.fy], resolution=[c.width, c.height],
                    principal_point=[c.cx, c.cy], camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=depth), static=True)
        else:
            # image-plane units, principal point at the centre; setup.toml has
            # no image size, so the frustum shows a nominal image of width f
            f = self.setup.rig.focal_length
            for side in ("left", "right"):
                self.rec.log(f"world/rig/{side}", rr.Pinhole(
                    focal_length=f, resolution=[f, f], principal_point=[f / 2, f / 2],
                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=depth), static=True)
        self._depth = depth

    def _aim_frustum(self, X_rig) -> None:
        """The frusta, once, at the median depth of points ``X_rig`` (rig
        frame) in the first camera."""
        if self._depth is None and len(X_rig):
            self._log_frustum(float(np.median(self.setup.rig.to_cameras(X_rig)[0, :, 2])))

    def _motion(self, k, t, est):
        m = est.motion
        if not m:
            return
        self._put("motion/omega/estimate", k, t, np.asarray(m["omega"]) * DEG)
        if m.get("translation"):
            self._put("motion/velocity/estimate", k, t, m["translation"][0])
        tm = self.true_motion
        if tm is not None:
            self._put("motion/omega/truth", k, t, np.asarray(tm["omega"]) * DEG)
            if tm.get("translation"):
                self._put("motion/velocity/truth", k, t, tm["translation"][0])

    def _scene(self, k, t, sample, cal):
        F = cal.corrected_robot().frames(sample.q)
        self._arm(k, t, F)
        self._put("world/rig", k, t, F[-1], _transforms)
        if not self._pixels:
            X, _ = self.setup.rig.triangulate(sample.uv_left, sample.uv_right)
            X = X[np.all(np.isfinite(X), axis=1)]
            self._aim_frustum(X)
            self._put("world/rig/measured", k, t, X, _points)
        p = cal.motion_point()
        if p is None:
            return
        pts = self.setup.object_points @ p.R.T + p.x[self._layout.p]
        if self._depth is None:         # no triangulated points: the predicted ones
            rig = np.linalg.inv(F[-1])
            self._aim_frustum(pts @ rig[:3, :3].T + rig[:3, 3])
        self._put("world/object/predicted", k, t, pts, _points)
        self._put("world/object/predicted/edges", k, t,
                  [pts[[i, j]] for i in range(len(pts)) for j in range(i + 1, len(pts))], _strips)
        self._centroids.append((k, t, pts.mean(axis=0)))

    def _log_trajectory(self):
        """The centroid's path so far, subsampled, at the newest recorded frame."""
        if not self._centroids:
            return
        k, t, _ = self._centroids[-1]
        path = np.array([c for _, _, c in self._centroids])
        stride = max(1, -(-len(path) // TRAJECTORY_POINTS))
        self.rec.set_time("sample", sequence=k)
        self.rec.set_time("time", duration=t)
        self.rec.log("world/object/trajectory",
                     rr.LineStrips3D([np.concatenate([path[::stride], path[-1:]])]))

    def _frame(self, k, t, sample, est, cal):
        self._motion(k, t, est)
        off = est.time_offset
        if off is not None and not self._time_offset:      # its plot joins the layout
            self._time_offset = True
            self.rec.send_blueprint(self._blueprint(False))
        if off is not None and off["value"] is not None:
            ms = 1e3 * off["value"], 2e3 * off["std"]
            self._put("time_offset/estimate", k, t, ms[0])
            self._put("time_offset/band", k, t, (ms[0] + ms[1], ms[0] - ms[1]))
        if est.accepted:
            self._scene(k, t, sample, cal)
