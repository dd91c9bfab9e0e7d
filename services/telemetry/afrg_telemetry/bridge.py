"""Core of the telemetry bridge: turns AFRG messages into rerun entities (no Zenoh here).

Every cell is logged under its own entity path ``/<cell>/`` (what the blueprint arranges):

- ``force/target``, ``force/estimate``, ``force/measured`` (F/T), ``force/true`` (simulation) —
  normal force, N; ``force/confidence`` — the estimate's confidence in [0, 1], every estimate
- ``tool/rotation_hz`` (true, simulation), ``tool/peak_hz`` (the PSD's peak: the acoustic
  estimate of the rotation frequency); ``process/mu``, ``process/sharpness`` (truth, simulation);
  ``force/arm`` — the arm's own coarse TCP force estimate, N; ``process/disc_life_used``,
  ``process/mu_predicted``, ``process/sharpness_predicted`` — the disc-life tracker's acoustic state, beside the truth
- ``psd/spectrogram`` — the last :attr:`TelemetryLogger.window_s` seconds of PSD frames as a
  colour-mapped image (time left to right, frequency bottom to top), with ``psd/peak`` and
  ``psd/rotation`` overlaid and ``psd/axis`` labels in Hz and s
- ``depth/surface`` — the edge's surface along the edge in mm (0 = the original edge, bars hang
  below it by the depth), ``depth/target_span`` — the span the job grinds at the pass's mean
  depth (what a uniform cut would look like)
- ``job/phase`` (state-timeline lane), ``events`` (text log: job events, faults, alerts)
- ``health/<service>/alive`` (1/0 series and an alive/lost lane), ``health/<service>/invalid``,
  ``/dropped``, ``/lockstep_misses`` (totals), ``rates/<service>`` (messages received + published
  per wall-clock second), and ``health/table`` (a Markdown table of all of them)
- ``robot`` — the UR5 from its URDF, joints driven by ``RobotState``; ``robot/tcp`` trail;
  ``workpiece/bar`` (both in the URDF's ``world`` frame)

Every entity is on the ``run_time`` timeline: seconds from the start of the run (see
:class:`RunClock`), in lock-step and real-time runs alike, plus ``tick``.
"""

from __future__ import annotations

import math
import tempfile
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from afrg_shared.cell import CellGeometry
from afrg_shared.messages import (ArmWrench, AudioChunk, DiscState, ForceEstimate, FreeSpeed, JobStatus, JointCommand,
                                  Message, ProcessTruth, PsdFrame, RobotState, Wrench)


#: The URDF's root link, and the world frame of the cell (afrg_shared.cell).
WORLD_FRAME = "world"
#: The timeline every entity is logged on: seconds since the start of the run.
TIMELINE = "run_time"
SCENE_BACKGROUND_RGB = (40, 44, 52)
WORKPIECE_RGB = (230, 140, 20)
ALIVE_RGB = (40, 170, 130)
LOST_RGB = (230, 30, 30)
PEAK_RGB = (255, 255, 255)
ROTATION_RGB = (0, 220, 255)
SURFACE_RGB = (230, 140, 20)
TARGET_SPAN_RGB = (60, 160, 255)
ARM_FORCE_RGB = (120, 110, 200)
FORCE_RGB = {"target": (160, 160, 160), "measured": (0, 190, 0), "estimate": (230, 0, 230), "true": (255, 90, 90)}
#: The spectrogram's colour map (perceptual; its maximum is yellow, its minimum dark violet).
SPECTROGRAM_COLORMAP = "viridis"
#: Pixels per PSD bin vertically (the image is scaled by a transform, not resampled).
SPECTROGRAM_PX_PER_BIN = 4.0
#: The depth profile (2 x 2000 floats) is re-logged every this many seconds of the run.
DEPTH_PERIOD_S = 0.5
JOB_PHASE_RGB = {"idle": (90, 90, 90), "queued": (120, 120, 160), "approach": (80, 140, 220),
                 "contact": (240, 200, 40), "grind": (40, 190, 70), "retract": (160, 110, 220),
                 "done": (60, 120, 60), "failed": LOST_RGB, "refused": (200, 60, 60), "stopped": (200, 120, 40)}
_GEOMETRY = CellGeometry()
#: Camera of the 3D view: from the front right, looking between the arm's base and the edge.
EYE_TARGET_M = (0.25, 0.10, 0.20)
EYE_POSITION_M = (1.05, -0.75, 0.65)
#: Counters of a stats reply that are lock-step misses (lock-step) or late periods (real time).
MISS_COUNTERS = ("lockstep_misses", "late_periods")


def series_style(rgb: tuple[int, ...], name: str, width: float = 1.0) -> rr.SeriesLines:
    """A plotted series' colour, legend name and width, drawn from every sample.

    No aggregation: with several samples per pixel (20 s of a 100 Hz stream in a few hundred
    pixels) a screenshot of rerun 0.41's web viewer with its default aggregation showed a steady
    3.05 N force at 6.1 N; drawing every sample is cheap at these rates.
    """
    return rr.SeriesLines(colors=[rgb], names=[name], widths=[width], aggregation_policy="off")


def rolling(seconds: float) -> rrb.VisibleTimeRange:
    """The last ``seconds`` before the time cursor on the run's timeline."""
    return rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds),
                                end=rrb.TimeRangeBoundary.cursor_relative())


def cell_dashboard(cell: str, *, robot: bool = True, window_s: float = 20.0) -> rrb.Container:
    """The views of one cell, every one rooted at ``/<cell>``."""
    scene = [f"/{cell}/robot/**", "/tf_static/**", f"/{cell}/workpiece/**"]
    spatial = rrb.Spatial3DView(
        origin="/", contents=scene, name=f"{cell}: UR5",
        background=rrb.Background(color=SCENE_BACKGROUND_RGB),  # the URDF's meshes are white
        eye_controls=rrb.EyeControls3D(position=EYE_POSITION_M, look_target=EYE_TARGET_M, eye_up=(0.0, 0.0, 1.0)),
        overrides={f"{cell}/robot/ur5/collision_geometries": rrb.EntityBehavior(visible=False)},
    ) if robot else rrb.TimeSeriesView(origin=f"/{cell}/process", name=f"{cell}: disc state")
    return rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"/{cell}/force", name=f"{cell}: normal force (N)",
                               time_ranges=[rolling(window_s)]),
            rrb.Spatial2DView(origin=f"/{cell}/psd", name=f"{cell}: PSD spectrogram (Hz; last seconds)"),
            rrb.TimeSeriesView(origin=f"/{cell}/tool", name=f"{cell}: tool rotation (Hz)",
                               time_ranges=[rolling(window_s)]),
            column_shares=[2, 2, 1.3],
        ),
        rrb.Horizontal(
            spatial,
            rrb.BarChartView(origin=f"/{cell}/depth", name=f"{cell}: surface along the edge (mm; 0 = original edge)"),
            # its own column, tall enough for the job's lane and five services' at the 1400 x 900
            # the dashboard is laid out for (the browser test and the docs' screenshot use it)
            rrb.StateTimelineView(origin=f"/{cell}", contents=[f"/{cell}/job/phase", f"/{cell}/health/**"],
                                  name=f"{cell}: job phase and services (red = lost)"),
            column_shares=[1.3, 2, 2],
        ),
        rrb.Horizontal(
            rrb.TextDocumentView(origin=f"/{cell}/health/table", name=f"{cell}: health"),
            rrb.TextLogView(origin=f"/{cell}/events", name=f"{cell}: events, faults, alerts"),
            rrb.TimeSeriesView(origin=f"/{cell}/rates", name=f"{cell}: message rates (msg/s)"),
            rrb.TimeSeriesView(origin=f"/{cell}/health", name=f"{cell}: alive (1/0), invalid, dropped, lock-step misses"),
            column_shares=[1.6, 2, 1.2, 1.2],
        ),
        row_shares=[3, 3, 2.4],
        name=cell,
    )


def blueprint(cells: list[str] | tuple[str, ...] = ("cell0",), *, robot_cell: str | None = None) -> rrb.Blueprint:
    """The layout: one tab per cell, and with several cells a tab comparing them.

    Parameters
    ----------
    cells
        The cells of the recording, in tab order.
    robot_cell
        The cell whose UR5 is drawn in 3D (rerun names the URDF's frames by link, so one recording
        holds one arm); the first cell when not given.
    """
    cells = list(cells) or ["cell0"]
    robot_cell = robot_cell or cells[0]
    tabs = [cell_dashboard(c, robot=c == robot_cell) for c in cells]
    if len(cells) > 1:
        tabs.append(rrb.Vertical(
            rrb.TimeSeriesView(origin="/", contents=[f"/{c}/force/**" for c in cells], name="normal force (N), all cells"),
            rrb.TimeSeriesView(origin="/", contents=[f"/{c}/tool/**" for c in cells], name="tool rotation (Hz), all cells"),
            rrb.StateTimelineView(origin="/", contents=[f"/{c}/job/phase" for c in cells]
                                  + [f"/{c}/health/**" for c in cells], name="job phases and services, all cells"),
            name="compare cells",
        ))
    # Following: the viewer shows the latest data, live or of a whole .rrd, instead of playing
    # from the start (on a software rasteriser a 1x replay takes minutes to reach the end).
    time_panel = rrb.TimePanel(timeline=TIMELINE, state="collapsed", play_state="following")
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=0), time_panel, collapse_panels=True)


class RunClock:
    """Seconds from the start of the run, from a message's own time stamp.

    A lock-step run's ``t`` is already simulated time from tick 0 (``origin_s = 0``). A
    real-time run stamps messages with the producing host's monotonic clock; the origin is then
    taken from the first message seen: its ``t`` less ``tick / rate_hz`` for the simulator's and
    the arm's per-tick streams (so it is the time of tick 0), else its ``t``.

    Parameters
    ----------
    origin_s
        A known origin, or ``None`` to take it from the first message.
    rate_hz
        The control rate, to place tick 0.
    """

    TICKED = (RobotState, Wrench, ProcessTruth)

    def __init__(self, origin_s: float | None = 0.0, rate_hz: float = 100.0) -> None:
        self.origin_s = origin_s
        self.rate_hz = rate_hz
        self.now_s = 0.0

    def __call__(self, msg: Message) -> float:
        if self.origin_s is None:
            ticks = msg.tick if isinstance(msg, self.TICKED) else 0
            self.origin_s = msg.t - ticks / self.rate_hz
        run_s = msg.t - self.origin_s
        self.now_s = max(self.now_s, run_s)
        return run_s


def dominant_frequency(psd: np.ndarray, f_start_hz: float, df_hz: float) -> float:
    """The PSD frame's peak: the power-weighted mean frequency of the strongest bin and its neighbours."""
    p = np.asarray(psd, dtype=np.float64)
    k = int(np.argmax(p))
    lo, hi = max(k - 1, 0), min(k + 2, p.size)
    weights = p[lo:hi]
    centre = float(np.dot(weights, np.arange(lo, hi)) / weights.sum()) if weights.sum() > 0 else float(k)
    return f_start_hz + centre * df_hz


def estimate_confidence(msg: ForceEstimate) -> float | None:
    """The estimate's confidence in [0, 1] (``ForceEstimate.confidence``, docs/estimator.md), logged
    as its own series ``force/confidence`` for every estimate, valid or not; None if absent."""
    value = getattr(msg, "confidence", None)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def estimate_sigma_n(msg: ForceEstimate) -> float | None:
    """The estimate's uncertainty as a 1-sigma force in N: the hook for issue 21's confidence band.

    ``ForceEstimate`` carries none yet (its ``confidence`` is a unitless score). Once the
    estimator publishes a field named ``confidence_n`` (1-sigma, N), the bridge logs
    ``force/estimate_lo`` and ``force/estimate_hi`` (estimate -/+ sigma) beside the estimate.
    """
    value = getattr(msg, "confidence_n", None)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


class TelemetryLogger:
    """Logs one cell's messages to a rerun recording stream, under ``/<cell>/``.

    Parameters
    ----------
    recording
        The stream to log to (file, gRPC viewer or relay is the caller's choice).
    cell
        The cell's name: the root of its entities.
    window_s
        Width of the rolling spectrogram, in seconds of the run.
    spectrogram_hz
        How often (per second of the run) the spectrogram image is re-logged.
    throttle_hz
        Upper rate for the other heavy entities (robot pose, depth profile).
    urdf_dir
        Where the URDF with STL meshes is written (a temporary directory when not given).
    clock
        The run's clock (lock-step, origin 0, when not given).
    robot
        Whether this cell's UR5 is drawn in 3D (one cell per recording, see :func:`blueprint`).
    """

    def __init__(self, recording: rr.RecordingStream, *, cell: str = "cell0", window_s: float = 4.0,
                 spectrogram_hz: float = 5.0, throttle_hz: float = 20.0, urdf_dir: str | Path | None = None,
                 clock: RunClock | None = None, robot: bool = True) -> None:
        self.rec = recording
        self.cell = cell
        self.window_s = window_s
        self.clock = clock or RunClock()
        self.robot = robot
        self._spec: deque = deque()  # (run_s, psd, peak_hz, rotation_hz)
        self._min_dt = {"psd": 1.0 / spectrogram_hz, "depth": DEPTH_PERIOD_S}
        self._throttle_dt = 1.0 / throttle_hz
        self._last: dict[str, float] = {}
        self._tcp_trail: deque = deque(maxlen=2000)
        self._joints = None
        self._rotation_hz = math.nan
        self._phase = ""
        self._span_mm: list[float] = []  # TCP x (mm) while the job grinds
        self._health: dict[str, dict] = {}
        self._axis_bins: tuple | None = None
        self.logged = 0
        # rerun's loaders may read the URDF after log_file_from_path returns: the directory
        # lives as long as the logger (a TemporaryDirectory is also removed at interpreter exit)
        self._urdf_tmp = None if urdf_dir else tempfile.TemporaryDirectory(prefix="afrg-urdf-")
        self._urdf_dir = Path(urdf_dir or self._urdf_tmp.name)

    def path(self, entity: str) -> str:
        """``entity`` under this cell's root."""
        return f"{self.cell}/{entity}"

    def _log(self, entity: str, *archetypes, static: bool = False) -> None:
        self.rec.log(self.path(entity), *archetypes, static=static)

    # ------------------------------------------------------------------ static scene

    def log_static_scene(self, send_blueprint: bool = True) -> None:
        """Styles, the robot model and (by default) the one-cell blueprint; call once per cell."""
        for name, rgb in FORCE_RGB.items():
            self._log(f"force/{name}", series_style(rgb, name, 1.5), static=True)
        for name in ("lo", "hi"):
            self._log(f"force/estimate_{name}", series_style((230, 0, 230, 110), f"estimate {name}", 0.8), static=True)
        self._log("force/confidence", series_style(FORCE_RGB["estimate"], "estimate confidence (0-1)", 1.0),
                  static=True)
        self._log("force/arm", series_style(ARM_FORCE_RGB, "arm (joint torques)", 1.0), static=True)
        self._log("tool/rotation_hz", series_style(ROTATION_RGB, "true rotation"), static=True)
        self._log("tool/peak_hz", series_style(PEAK_RGB, "PSD peak (acoustic estimate)"), static=True)
        self._log("job/phase", rr.StateConfiguration(values=list(JOB_PHASE_RGB), colors=list(JOB_PHASE_RGB.values())),
                  static=True)
        if self.robot:
            self._log_robot_model()
        self._log_workpiece()
        if send_blueprint:
            self.rec.send_blueprint(blueprint([self.cell], robot_cell=self.cell if self.robot else None))

    def _log_robot_model(self) -> None:
        try:
            from afrg_shared.ur5 import ur5_urdf_with_stl_meshes
            from rerun.urdf import UrdfTree

            urdf = ur5_urdf_with_stl_meshes(self._urdf_dir)
            self.rec.log_file_from_path(urdf, entity_path_prefix=self.path("robot"), static=True)
            tree = UrdfTree.from_file_path(urdf)
            self._joints = [j for j in tree.joints() if j.joint_type in ("revolute", "continuous")]
        except Exception as exc:  # the plots are still useful without the 3D model
            self._log("events", rr.TextLog(f"robot model unavailable: {exc}", level="WARN"), static=True)
            self._joints = []
        # the TCP trail is in world coordinates: without its frame it has no path to the view's
        self._log("robot/tcp", rr.CoordinateFrame(WORLD_FRAME), static=True)

    def _log_workpiece(self) -> None:
        g = _GEOMETRY
        bar_height_m = 0.04  # only the top edge matters; a short bar reads as "the clamped work"
        self._log("workpiece/bar", rr.Boxes3D(
            centers=[(g.workpiece_start_x_m + g.workpiece_length_m / 2, g.workpiece_y_m,
                      g.workpiece_top_z_m - bar_height_m / 2)],
            half_sizes=[(g.workpiece_length_m / 2, g.workpiece_thickness_m / 2, bar_height_m / 2)],
            colors=[WORKPIECE_RGB], fill_mode="solid"), rr.CoordinateFrame(WORLD_FRAME), static=True)

    # ------------------------------------------------------------------ messages

    def _due(self, name: str, t: float) -> bool:
        last = self._last.get(name)
        if last is not None and 0.0 <= t - last < self._min_dt.get(name, self._throttle_dt):
            return False
        self._last[name] = t
        return True

    def _time(self, msg: Message) -> float:
        run_s = self.clock(msg)
        self.rec.set_time(TIMELINE, duration=run_s)
        tick = getattr(msg, "tick", None)
        if tick is not None:
            self.rec.set_time("tick", sequence=tick)
        return run_s

    def _now(self) -> None:
        """The time cursor at the latest time of the run (for what has no time stamp of its own)."""
        self.rec.set_time(TIMELINE, duration=self.clock.now_s)

    def log(self, key: str, msg: Message) -> None:
        """Log one message received on ``key``."""
        run_s = self._time(msg)
        if isinstance(msg, ForceEstimate):
            confidence = estimate_confidence(msg)
            if confidence is not None:
                self._log("force/confidence", rr.Scalars(confidence))
            if msg.valid:
                self._log("force/estimate", rr.Scalars(msg.force_n))
                sigma = estimate_sigma_n(msg)
                if sigma is not None:
                    self._log("force/estimate_lo", rr.Scalars(msg.force_n - sigma))
                    self._log("force/estimate_hi", rr.Scalars(msg.force_n + sigma))
        elif isinstance(msg, Wrench):
            self._log("force/measured", rr.Scalars(msg.normal_force_n))
        elif isinstance(msg, ProcessTruth):
            self._log_truth(msg, run_s)
        elif isinstance(msg, PsdFrame):
            self._log_psd(msg, run_s)
        elif isinstance(msg, RobotState):
            self._log_robot(msg, run_s)
        elif isinstance(msg, JobStatus):
            self._log_job(msg)
        elif isinstance(msg, AudioChunk):
            if self._due("audio", run_s) and msg.samples.size:
                rms = float(np.sqrt(np.mean(np.square(msg.samples, dtype=np.float64))))
                self._log("audio/rms", rr.Scalars(rms))
        elif isinstance(msg, FreeSpeed):
            self._log("tool/free_speed_hz", rr.Scalars(msg.hz))
        elif isinstance(msg, ArmWrench):
            self._log("force/arm", rr.Scalars(msg.normal_force_n))
        elif isinstance(msg, DiscState):
            self._log("process/disc_life_used", rr.Scalars(msg.life_used))
            self._log("process/mu_predicted", rr.Scalars(msg.mu_predicted))
            self._log("process/sharpness_predicted", rr.Scalars(msg.sharpness))
        elif isinstance(msg, JointCommand):
            pass  # the robot pose shows its effect
        self.logged += 1

    def _log_truth(self, msg: ProcessTruth, run_s: float) -> None:
        self._rotation_hz = msg.tool_speed_rad_s / (2 * np.pi)
        self._log("force/true", rr.Scalars(msg.fn_true_n))
        self._log("tool/rotation_hz", rr.Scalars(self._rotation_hz))
        self._log("process/mu", rr.Scalars(msg.mu))
        self._log("process/sharpness", rr.Scalars(msg.sharpness))
        if self._due("depth", run_s):
            depth = np.asarray(msg.depth_mm, dtype=np.float32)
            x_mm = ((msg.depth_x0_m + msg.depth_dx_m * np.arange(depth.size)) * 1e3).astype(np.float32)
            self._log("depth/surface", rr.BarChart(-depth, abscissa=x_mm, color=SURFACE_RGB))
            if len(self._span_mm) >= 2:
                lo, hi = min(self._span_mm), max(self._span_mm)
                inside = (x_mm >= lo) & (x_mm <= hi)
                mean = float(depth[inside].mean()) if inside.any() else 0.0
                self._log("depth/target_span", rr.BarChart(np.where(inside, -mean, 0.0).astype(np.float32),
                                                           abscissa=x_mm, color=(*TARGET_SPAN_RGB, 90)))

    def _log_psd(self, msg: PsdFrame, run_s: float) -> None:
        psd = np.asarray(msg.psd, dtype=np.float32)
        peak = dominant_frequency(psd, msg.f_start_hz, msg.df_hz)
        self._spec.append((run_s, psd, peak, self._rotation_hz))
        while self._spec and self._spec[0][0] < run_s - self.window_s:
            self._spec.popleft()
        self._log("tool/peak_hz", rr.Scalars(peak))
        if not self._due("psd", run_s):
            return
        frames = [f for f in self._spec if f[1].size == psd.size]
        n = psd.size
        image = np.flipud(np.stack([f[1] for f in frames], axis=1))  # low frequencies at the bottom
        # 1..255: a depth of 0 is "no data" to the viewer
        self._log("psd/spectrogram", rr.DepthImage((1 + np.clip(image, 0, 1) * 254).astype(np.uint8), meter=1.0,
                                                   colormap=SPECTROGRAM_COLORMAP, depth_range=(0.0, 255.0)),
                  rr.Transform3D(scale=(1.0, SPECTROGRAM_PX_PER_BIN, 1.0)))

        def row(f_hz: float) -> float:  # image y of frequency f (pixel centres; y grows downwards)
            return (n - 0.5 - (f_hz - msg.f_start_hz) / msg.df_hz) * SPECTROGRAM_PX_PER_BIN

        x = np.arange(len(frames), dtype=np.float32) + 0.5
        self._log("psd/peak", rr.LineStrips2D([np.column_stack([x, [row(f[2]) for f in frames]])],
                                              colors=[PEAK_RGB], radii=[0.6], labels=["PSD peak"]))
        rot = [(xi, row(f[3])) for xi, f in zip(x, frames) if math.isfinite(f[3])
               and msg.f_start_hz <= f[3] <= msg.f_start_hz + (n - 1) * msg.df_hz]
        if rot:
            self._log("psd/rotation", rr.LineStrips2D([np.asarray(rot, dtype=np.float32)], colors=[ROTATION_RGB],
                                                      radii=[0.4], labels=["true rotation"]))
        self._log_psd_axis(msg, len(frames), row)

    def _log_psd_axis(self, msg: PsdFrame, width: int, row) -> None:
        """Frequency labels every 50 Hz left of the image, the time span under it."""
        n = msg.psd.size
        key = (msg.f_start_hz, msg.df_hz, n, width)
        if key == self._axis_bins:
            return
        self._axis_bins = key
        top = msg.f_start_hz + (n - 1) * msg.df_hz
        ticks = np.arange(math.ceil(msg.f_start_hz / 50.0) * 50.0, top + 1e-9, 50.0)
        self._log("psd/axis/hz", rr.Points2D([(-2.0, row(f)) for f in ticks], radii=[0.8], colors=[(200, 200, 200)],
                                             labels=[f"{f:.0f} Hz" for f in ticks]), static=True)
        bottom = n * SPECTROGRAM_PX_PER_BIN + 6.0
        self._log("psd/axis/time", rr.Points2D([(0.0, bottom), (float(width), bottom)], radii=[0.8],
                                               colors=[(200, 200, 200)],
                                               labels=[f"-{self.window_s:g} s", "now"]), static=True)

    def _log_robot(self, msg: RobotState, run_s: float) -> None:
        self._tcp_trail.append(np.asarray(msg.tcp_pos_m, dtype=np.float32))
        if self._phase in ("contact", "grind"):
            self._span_mm.append(float(msg.tcp_pos_m[0]) * 1e3)
        if self._due("robot", run_s):
            if self._joints:
                for joint, angle in zip(self._joints, msg.q_rad):
                    self._log("robot/joints", joint.compute_transform(float(angle), clamp=False))
            self._log("robot/tcp", rr.LineStrips3D([np.stack(self._tcp_trail)], radii=0.0008, colors=[(80, 200, 255)]))

    def _log_job(self, msg: JobStatus) -> None:
        if msg.state == "approach" and self._phase != "approach":
            self._span_mm = []  # a new pass
        self._phase = msg.state
        text = f"job {msg.job_id}: {msg.state} {msg.progress:.0%} {msg.reason}".strip()
        level = "ERROR" if msg.state in ("failed", "refused") else "WARN" if msg.state == "stopped" else "INFO"
        self._log("events", rr.TextLog(text, level=level))
        self._log("job/phase", rr.StateChange(state=[msg.state]))
        for name, value in msg.metrics.items():
            self._log(f"job/metrics/{name}", rr.Scalars(value))
        if "target_force_n" in msg.metrics:
            self._log("force/target", rr.Scalars(msg.metrics["target_force_n"]))

    # ------------------------------------------------------------------ health

    def _service(self, service: str) -> dict:
        if service not in self._health:
            self._health[service] = {"alive": None, "rate_hz": math.nan, "invalid": 0, "dropped": 0, "misses": 0,
                                     "count": None, "wall_s": None}
            self._log(f"health/{service}/alive", rr.StateConfiguration(
                values=["alive", "lost"], colors=[ALIVE_RGB, LOST_RGB]), static=True)
        return self._health[service]

    def log_health(self, service: str, alive: bool) -> None:
        """A service's liveliness token appeared (``alive``) or went away (lost)."""
        h = self._service(service)
        was = h["alive"]
        h["alive"] = alive
        self._now()
        state = "alive" if alive else "lost"
        self._log(f"health/{service}/alive", rr.Scalars(1.0 if alive else 0.0), rr.StateChange(state=[state]))
        if was is not None or not alive:
            self._log("events", rr.TextLog(f"service {service} {'is back' if alive else 'LOST'}",
                                           level="INFO" if alive else "ERROR"))
        if not alive:
            h["rate_hz"] = 0.0
            h["count"] = None
        self._log_table()

    def log_stats(self, service: str, stats: dict, wall_s: float) -> None:
        """One stats reply of ``service``, received at monotonic ``wall_s``: rates and counters."""
        h = self._service(service)
        self._now()
        keys = stats.get("keys") or {}
        total = {name: sum(int(c.get(name, 0) or 0) for c in keys.values() if isinstance(c, dict))
                 for name in ("received", "published", "invalid", "dropped")}
        count = total["received"] + total["published"]
        if h["count"] is not None and wall_s > h["wall_s"]:
            h["rate_hz"] = max(0.0, (count - h["count"]) / (wall_s - h["wall_s"]))
            self._log(f"rates/{service}", rr.Scalars(h["rate_hz"]))
        h["count"], h["wall_s"] = count, wall_s
        misses = sum(int(stats[n]) for n in MISS_COUNTERS if isinstance(stats.get(n), (int, float)))
        for name, value in (("invalid", total["invalid"]), ("dropped", total["dropped"])):
            if value > h[name]:
                self._log("events", rr.TextLog(f"{service}: {value - h[name]} more {name} message(s) ({value} in all)",
                                               level="WARN"))
            h[name] = value
            self._log(f"health/{service}/{name}", rr.Scalars(float(value)))
        if any(n in stats for n in MISS_COUNTERS):
            if misses > h["misses"]:
                self._log("events", rr.TextLog(f"{service}: {misses - h['misses']} more lock-step miss(es) / late "
                                               f"period(s) ({misses} in all)", level="WARN"))
            h["misses"] = misses
            self._log(f"health/{service}/lockstep_misses", rr.Scalars(float(misses)))
        self._log_table()

    def _log_table(self) -> None:
        rows = ["| service | state | msg/s | invalid | dropped | misses |", "|---|---|---:|---:|---:|---:|"]
        for name, h in sorted(self._health.items()):
            state = "**LOST**" if h["alive"] is False else "alive" if h["alive"] else "?"
            rate = f"{h['rate_hz']:.0f}" if math.isfinite(h["rate_hz"]) else "–"
            rows.append(f"| {name} | {state} | {rate} | {h['invalid']} | {h['dropped']} | {h['misses']} |")
        lost = [n for n, h in self._health.items() if h["alive"] is False]
        head = f"**{len(lost)} service(s) lost: {', '.join(sorted(lost))}**" if lost else "all services alive"
        self._log("health/table", rr.TextDocument("\n".join([head, "", *rows]), media_type="text/markdown"))
