"""Core of the telemetry bridge: turns AFRG messages into rerun entities (no Zenoh here).

Entity layout (what the blueprint arranges):

- ``force/target``, ``force/estimate``, ``force/measured``, ``force/true`` — normal force, N
- ``tool/rotation_hz`` — tool rotation frequency; ``process/mu``, ``process/sharpness``
- ``psd/spectrogram`` — rolling image of the last PSD frames (frequency x time)
- ``robot`` — the UR5 from its URDF, joints driven by ``RobotState``; ``robot/tcp`` trail;
  ``workpiece/bar`` — the clamped bar (both in the URDF's ``world`` frame)
- ``depth/profile`` — depth along the edge (mm), throttled
- ``job/status`` (text log), ``health/<service>`` (text log), ``health/<service>/<key>/<counter>``
"""

from __future__ import annotations

import tempfile
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from afrg_shared.cell import CellGeometry
from afrg_shared.messages import (AudioChunk, ForceEstimate, JobStatus, JointCommand, Message, ProcessTruth,
                                  PsdFrame, RobotState, Wrench)


#: The URDF's root link, and the world frame of the cell (afrg_shared.cell).
WORLD_FRAME = "world"
SCENE_BACKGROUND_RGB = (40, 44, 52)
WORKPIECE_RGB = (230, 140, 20)
_GEOMETRY = CellGeometry()
#: Camera of the 3D view: from the front right, looking between the arm's base and the edge.
EYE_TARGET_M = (0.25, 0.10, 0.20)
EYE_POSITION_M = (1.05, -0.75, 0.65)


def blueprint() -> rrb.Blueprint:
    """The default layout of a cell recording."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="force", name="Normal force (N)"),
                rrb.TimeSeriesView(origin="tool", name="Tool rotation (Hz)"),
            ),
            rrb.Horizontal(
                # tf_static holds the URDF's fixed frames: without it the links cannot be placed
                rrb.Spatial3DView(
                    origin="/", contents=["/robot/**", "/tf_static/**", "/workpiece/**"], name="UR5",
                    background=rrb.Background(color=SCENE_BACKGROUND_RGB),  # the URDF's meshes are white
                    eye_controls=rrb.EyeControls3D(position=EYE_POSITION_M, look_target=EYE_TARGET_M,
                                                   eye_up=(0.0, 0.0, 1.0)),
                    overrides={"robot/ur5/collision_geometries": rrb.EntityBehavior(visible=False)},
                ),
                rrb.Spatial2DView(origin="psd", name="PSD spectrogram"),
                rrb.TimeSeriesView(origin="process", name="Disc state"),
            ),
            rrb.Horizontal(
                rrb.BarChartView(origin="depth", name="Depth along the edge (mm)"),
                rrb.TextLogView(origin="job", name="Job"),
                rrb.TextLogView(origin="health", name="Health"),
            ),
        ),
        collapse_panels=True,
    )


class TelemetryLogger:
    """Logs messages to one rerun recording stream.

    Parameters
    ----------
    recording
        The stream to log to (file, gRPC viewer or relay is the caller's choice).
    spectrogram_frames
        Width of the rolling spectrogram, in frames.
    throttle_hz
        Upper rate for heavy entities (robot pose, depth profile, spectrogram image).
    """

    def __init__(self, recording: rr.RecordingStream, *, spectrogram_frames: int = 200,
                 throttle_hz: float = 20.0, urdf_dir: str | Path | None = None) -> None:
        self.rec = recording
        self._spec = deque(maxlen=spectrogram_frames)
        self._min_dt = 1.0 / throttle_hz
        self._last: dict[str, float] = {}
        self._tcp_trail: deque = deque(maxlen=2000)
        self._joints = None
        self.logged = 0
        # rerun's loaders may read the URDF after log_file_from_path returns: the directory
        # lives as long as the logger (a TemporaryDirectory is also removed at interpreter exit)
        self._urdf_tmp = None if urdf_dir else tempfile.TemporaryDirectory(prefix="afrg-urdf-")
        self._urdf_dir = Path(urdf_dir or self._urdf_tmp.name)

    # ------------------------------------------------------------------ static scene

    def log_static_scene(self) -> None:
        """The robot model and the blueprint; call once per recording."""
        try:
            from afrg_shared.ur5 import ur5_urdf_with_stl_meshes
            from rerun.urdf import UrdfTree

            urdf = ur5_urdf_with_stl_meshes(self._urdf_dir)
            self.rec.log_file_from_path(urdf, entity_path_prefix="robot", static=True)
            tree = UrdfTree.from_file_path(urdf)
            self._joints = [j for j in tree.joints() if j.joint_type in ("revolute", "continuous")]
        except Exception as exc:  # the plots are still useful without the 3D model
            self.rec.log("health/telemetry", rr.TextLog(f"robot model unavailable: {exc}", level="WARN"),
                         static=True)
            self._joints = []
        g = _GEOMETRY
        bar_height_m = 0.04  # only the top edge matters; a short bar reads as "the clamped work"
        self.rec.log("workpiece/bar", rr.Boxes3D(
            centers=[(g.workpiece_start_x_m + g.workpiece_length_m / 2, g.workpiece_y_m,
                      g.workpiece_top_z_m - bar_height_m / 2)],
            half_sizes=[(g.workpiece_length_m / 2, g.workpiece_thickness_m / 2, bar_height_m / 2)],
            colors=[WORKPIECE_RGB], fill_mode="solid"), rr.CoordinateFrame(WORLD_FRAME), static=True)
        # the TCP trail is in world coordinates: without its frame it has no path to the view's
        self.rec.log("robot/tcp", rr.CoordinateFrame(WORLD_FRAME), static=True)
        self.rec.send_blueprint(blueprint())

    # ------------------------------------------------------------------ messages

    def _due(self, name: str, t: float) -> bool:
        last = self._last.get(name)
        if last is not None and 0.0 <= t - last < self._min_dt:
            return False
        self._last[name] = t
        return True

    def _time(self, msg: Message) -> None:
        self.rec.set_time("sim_time", duration=msg.t)
        tick = getattr(msg, "tick", None)
        if tick is not None:
            self.rec.set_time("tick", sequence=tick)

    def log(self, key: str, msg: Message) -> None:
        """Log one message received on ``key``."""
        self._time(msg)
        if isinstance(msg, ForceEstimate):
            if msg.valid:
                self.rec.log("force/estimate", rr.Scalars(msg.force_n))
        elif isinstance(msg, Wrench):
            self.rec.log("force/measured", rr.Scalars(msg.normal_force_n))
        elif isinstance(msg, ProcessTruth):
            self.rec.log("force/true", rr.Scalars(msg.fn_true_n))
            self.rec.log("tool/rotation_hz", rr.Scalars(msg.tool_speed_rad_s / (2 * np.pi)))
            self.rec.log("process/mu", rr.Scalars(msg.mu))
            self.rec.log("process/sharpness", rr.Scalars(msg.sharpness))
            if self._due("depth", msg.t):
                self.rec.log("depth/profile", rr.BarChart(np.asarray(msg.depth_mm, dtype=np.float32)))
        elif isinstance(msg, PsdFrame):
            self._spec.append(np.asarray(msg.psd, dtype=np.float32))
            if self._due("psd", msg.t):
                image = np.flipud(np.stack(self._spec, axis=1))  # low frequencies at the bottom
                self.rec.log("psd/spectrogram", rr.Image((image * 255).astype(np.uint8)))
        elif isinstance(msg, RobotState):
            self._tcp_trail.append(np.asarray(msg.tcp_pos_m, dtype=np.float32))
            if self._due("robot", msg.t):
                if self._joints:
                    for joint, angle in zip(self._joints, msg.q_rad):
                        self.rec.log("robot/joints", joint.compute_transform(float(angle), clamp=False))
                self.rec.log("robot/tcp", rr.LineStrips3D([np.stack(self._tcp_trail)], radii=0.0008,
                                                          colors=[(80, 200, 255)]))
        elif isinstance(msg, JobStatus):
            text = f"{msg.job_id}: {msg.state} {msg.progress:.0%} {msg.reason}".strip()
            self.rec.log("job/status", rr.TextLog(text, level="ERROR" if msg.state in ("failed", "refused") else "INFO"))
            for name, value in msg.metrics.items():
                self.rec.log(f"job/metrics/{name}", rr.Scalars(value))
            if "target_force_n" in msg.metrics:
                self.rec.log("force/target", rr.Scalars(msg.metrics["target_force_n"]))
        elif isinstance(msg, AudioChunk):
            if self._due("audio", msg.t) and msg.samples.size:
                rms = float(np.sqrt(np.mean(np.square(msg.samples, dtype=np.float64))))
                self.rec.log("audio/rms", rr.Scalars(rms))
        elif isinstance(msg, JointCommand):
            pass  # the robot pose shows its effect
        self.logged += 1

    def log_health(self, service: str, alive: bool) -> None:
        self.rec.log(f"health/{service}", rr.TextLog("alive" if alive else "gone",
                                                      level="INFO" if alive else "WARN"))

    def log_stats(self, service: str, stats: dict) -> None:
        for key, counters in (stats.get("keys") or {}).items():
            short = key.split("/", 2)[-1].replace("/", "_")
            for name in ("invalid", "dropped"):
                value = counters.get(name)
                if isinstance(value, (int, float)):
                    self.rec.log(f"health/{service}/{short}/{name}", rr.Scalars(float(value)))
