"""The rerun web viewer shows the dashboard of a cell recording, as a person would see it.

The real ``rerun --serve-web`` binary and headless Chromium opening the viewer page
(:mod:`afrg_telemetry.webview`), twice:

- a synthetic stream through the bridge's :class:`~afrg_telemetry.bridge.TelemetryLogger`
  (blueprint, robot model, force scalars, PSD frames of a tool speeding up, a service lost
  half-way, depth) sent to the viewer's gRPC port: the screenshot shows the two force series in
  colours picked for the test, the arm and the workpiece, the spectrogram's peak row rising with
  the tool speed, the lost service's lane red and the depth bars;
- a real ``afrg up`` run (F/T feedback, a short fixed-point job) whose audio service the test
  starts itself and kills by PID 2.5 s of run time into contact: the recording holds the loss at
  the kill's run time and a depth abscissa in millimetres along the edge; its ``run.rrd``,
  compacted, served by the viewer: the spectrogram's peak row falls as the loaded tool slows, the
  audio service's lane is red and no other one is, the depth bars are drawn.
  ``AFRG_DASHBOARD_PNG=FILE`` also writes the dashboard, once it has stopped changing, to FILE
  (docs/telemetry.md regenerates the docs' screenshot this way).

Every check waits on its condition in the screenshots, with a deadline: on the software
rasteriser a loaded 2-core machine draws about a frame a second (see :mod:`afrg_telemetry.webview`).
The screenshots are saved in ``tmp_path``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
import warnings
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.chunk as rc
from PIL import Image
from prerequisites import missing_prerequisite

from afrg_shared.cell import HOME_Q_RAD, CellGeometry
from afrg_shared.config import ZenohSettings
from afrg_shared.examples import example_messages
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate, JobStatus, ProcessTruth, PsdFrame, RobotState, Wrench
from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for
from afrg_shared.session import open_session
from afrg_stack.up import UpOptions, service_argv
from afrg_telemetry.bridge import (ALIVE_RGB, LOST_RGB, SCENE_BACKGROUND_RGB, SURFACE_RGB, WORKPIECE_RGB,
                                   TelemetryLogger)
from afrg_telemetry.webview import (CHROMIUM, Settled, WebViewer, headless_chromium, optimized, save_small_png,
                                   serve_web, watch)

ESTIMATE_RGB = (230, 0, 230)   # magenta and green: colours the viewer's own UI does not use
MEASURED_RGB = (0, 190, 0)
KEYS = CellKeys()
#: The bottom and the top of the viridis colour map: the spectrogram's background (no power), its peak.
VIRIDIS_BOTTOM_RGB = (68, 1, 84)
VIRIDIS_TOP_RGB = (253, 231, 37)
#: The viewer fills a state lane with its configured colour lightened by about a fifth of white
#: (measured in rerun 0.41: alive (40, 170, 130) is drawn (86, 188, 157)).
LANE_WHITE_SHARE = 0.215
#: How long a check may wait for the viewer to draw what it looks for.
DRAW_DEADLINE_S = 420.0
#: Run time after the job's contact at which the real run's audio service is killed: the
#: spectrogram's last window (4 s) then holds the free-running tool and the loaded one.
KILL_AFTER_CONTACT_S = 2.5


@pytest.fixture(scope="session")
def chromium() -> str:
    """Debian's chromium (``apt-get install chromium``; .ci/run installs it on a CI machine)."""
    if not Path(CHROMIUM).exists():
        missing_prerequisite("the rerun web viewer (headless Chromium)",
                             f"no {CHROMIUM}: apt-get install --no-install-recommends chromium")
    return CHROMIUM


# ---------------------------------------------------------------------------- what the screenshot shows

def pixels_near(image: Image.Image, rgb: tuple[int, int, int], tolerance: int = 60) -> int:
    """How many pixels lie within ``tolerance`` (per channel) of ``rgb``."""
    pixels = np.asarray(image.convert("RGB"), dtype=np.int16)
    return int(np.all(np.abs(pixels - np.array(rgb)) <= tolerance, axis=-1).sum())


def scene_pixels(image: Image.Image) -> tuple[int, int]:
    """In the 3D view (found by its background colour): pixels of the workpiece and of the arm.

    The URDF's meshes are light grey to white under the viewer's lighting, and nothing else in
    that view is that bright.
    """
    pixels = np.asarray(image.convert("RGB"), dtype=np.int16)
    background = np.all(np.abs(pixels - np.array(SCENE_BACKGROUND_RGB)) <= 12, axis=-1)
    if background.sum() < 10_000:
        return 0, 0
    # the view's columns, then its rows among them, are mostly background; the UI's dark text and
    # the time panel's track match here and there
    per_col = background.sum(axis=0)
    cols = np.flatnonzero(per_col >= per_col.max() / 2)
    in_view = background[:, cols[0]:cols[-1] + 1].mean(axis=1)
    rows = np.flatnonzero(in_view >= 0.5)
    view = np.asarray(image.convert("RGB"), dtype=np.int16)[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    arm = int(np.all(view >= 190, axis=-1).sum())
    # the bar's faces are its colour shaded by the light: the same hue, darker
    r, g, b = (view[..., i] for i in range(3))
    hue = WORKPIECE_RGB[1] / WORKPIECE_RGB[0]
    workpiece = (r >= 100) & (r - b >= 80) & (np.abs(g / np.maximum(r, 1) - hue) <= 0.12)
    return int(workpiece.sum()), arm


def depth_bar_pixels(image: Image.Image) -> int:
    """Pixels of the depth bars: the surface colour (the 3D view's bar, of that colour too, is drawn
    shaded, darker than this tolerance)."""
    return pixels_near(image, SURFACE_RGB, tolerance=25)


def spectrogram_peak_shift_px(image: Image.Image) -> float:
    """How far (screen pixels, up positive) the spectrogram's ridge (the strongest bins, the top of
    the colour map) moves from the oldest third of the image to the newest third; 0 when no
    spectrogram is drawn.

    The image is found by its dark-violet background (the bottom of the colour map); in each of
    its columns the ridge is the pixel nearest the colour map's yellow top (the white peak line,
    the cyan rotation line and the grey labels are far from it).
    """
    pixels = np.asarray(image.convert("RGB"), dtype=np.int16)
    dark = np.all(np.abs(pixels - np.array(VIRIDIS_BOTTOM_RGB)) <= 30, axis=-1)
    if dark.sum() < 2000:
        return 0.0
    rows, cols = np.nonzero(dark)
    top, bottom = np.percentile(rows, [1, 99]).astype(int)
    left, right = np.percentile(cols, [1, 99]).astype(int)
    left += (right - left) // 10  # the frequency labels overlap the image's left edge
    box = pixels[top:bottom + 1, left:right + 1]
    distance = np.abs(box - np.array(VIRIDIS_TOP_RGB)).max(axis=-1)
    ridge_rows, ridge_cols = distance.argmin(axis=0), np.flatnonzero(distance.min(axis=0) <= 60)
    if ridge_cols.size < 30:
        return 0.0
    third = box.shape[1] / 3.0
    old = ridge_rows[ridge_cols[ridge_cols <= third]]
    new = ridge_rows[ridge_cols[ridge_cols >= 2 * third]]
    return float(np.median(old) - np.median(new)) if old.size and new.size else 0.0


def lane_fill(rgb: tuple[int, int, int]) -> np.ndarray:
    """The colour a state lane configured as ``rgb`` is drawn in."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return np.round(rgb + (255.0 - rgb) * LANE_WHITE_SHARE).astype(np.int16)


def lane_lost_fractions(image: Image.Image) -> list[float]:
    """The services' alive/lost lanes, top to bottom: for each, the share of it drawn red (lost).

    A lane is a band of rows with at least 40 pixels of the alive or the lost colour.
    """
    pixels = np.asarray(image.convert("RGB"), dtype=np.int16)
    alive, lost = (np.all(np.abs(pixels - lane_fill(rgb)) <= 20, axis=-1) for rgb in (ALIVE_RGB, LOST_RGB))
    in_lane = (alive | lost).sum(axis=1) >= 40
    fractions, start = [], None
    for y, flag in enumerate([*in_lane, False]):
        if flag and start is None:
            start = y
        elif not flag and start is not None:
            red, green = int(lost[start:y].sum()), int(alive[start:y].sum())
            if y - start >= 4:  # a lane's bar, not a line of text
                fractions.append(red / (red + green))
            start = None
    return fractions


def look(devtools, viewer: WebViewer, ready, tmp_path: Path, name: str) -> Image.Image:
    """The viewer page once ``ready(screenshot)`` holds (or at the deadline), saved as ``name``."""
    shot, _, took_s = watch(devtools, viewer, ready, DRAW_DEADLINE_S, poll_s=2.0)
    shot.save(tmp_path / name)
    print(f"{name}: {took_s:.0f} s to draw")
    return shot


# ---------------------------------------------------------------------------- a synthetic stream

def stream_cell_recording(grpc_port: int, tmp_path: Path, ticks: int = 300) -> None:
    """What ``afrg telemetry --rerun-connect`` sends: the static scene, then a few seconds of a job
    in which the tool speeds up and the audio service is lost half-way."""
    # Chunks are flushed once, at the end: the viewer ingests a few messages per frame, so a few
    # large chunks are drawn in seconds where a live stream's many small ones take minutes here.
    rec = rr.RecordingStream("afrg-web-viewer-test", recording_id="web-viewer-test",
                             batcher_config=rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=3600),
                                                                  flush_num_bytes=1 << 30))
    rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy")
    logger = TelemetryLogger(rec, urdf_dir=tmp_path / "urdf")
    logger.log_static_scene()
    rec.log("cell0/force/estimate", rr.SeriesLines(colors=[ESTIMATE_RGB], widths=[3.0], names=["estimate"]),
            static=True)
    rec.log("cell0/force/measured", rr.SeriesLines(colors=[MEASURED_RGB], widths=[3.0], names=["measured"]),
            static=True)
    templates = {type(m): m for m in example_messages()}
    bins = np.arange(35)
    depth_x0_m, depth_dx_m = 0.0, 5e-5
    x_mm = (depth_x0_m + depth_dx_m * np.arange(2000)) * 1e3
    depth_mm = np.where((x_mm > 20.0) & (x_mm < 60.0), 0.05, 0.0).astype(np.float32)
    logger.log_health("robot_sim", True)
    logger.log_health("audio", True)
    for tick in range(ticks):
        t = tick * 0.01
        speed = 2700.0 + 400.0 * tick / ticks  # the tool speeds up: 430 -> 494 Hz
        logger.log(KEYS.force_estimate, dataclasses.replace(
            templates[ForceEstimate], t=t, tick=tick, force_n=3.0 + 0.8 * math.sin(t * 6.0)))
        logger.log(KEYS.force_measured, dataclasses.replace(
            templates[Wrench], t=t, tick=tick, normal_force_n=3.0 + 0.6 * math.cos(t * 4.0)))
        logger.log(KEYS.process_truth, dataclasses.replace(
            templates[ProcessTruth], t=t, tick=tick, tool_speed_rad_s=speed, depth_x0_m=depth_x0_m,
            depth_dx_m=depth_dx_m, depth_mm=depth_mm))
        # the microphone hears the rotation: a 10 Hz-wide peak at the tool's frequency
        psd = np.exp(-0.5 * ((250.0 + 10.0 * bins - speed / (2 * math.pi)) / 10.0) ** 2).astype(np.float32)
        logger.log(KEYS.audio_psd, dataclasses.replace(templates[PsdFrame], t=t, tick=tick, f_start_hz=250.0,
                                                       df_hz=10.0, psd=psd))
        if tick % 10 == 0:  # the arm at home, shoulder sweeping a little
            q = np.array(HOME_Q_RAD) + np.array([0.2 * math.sin(t), 0, 0, 0, 0, 0])
            logger.log(KEYS.robot_state, dataclasses.replace(templates[RobotState], t=t, tick=tick, q_rad=q))
        if tick == ticks // 2:
            logger.log_health("audio", False)  # killed half-way: lost from here on
    rec.flush()
    assert logger.logged == 4 * ticks + ticks // 10


def synthetic_dashboard_drawn(shot: Image.Image) -> bool:
    """Everything the synthetic recording holds is on screen."""
    workpiece, arm = scene_pixels(shot)
    return (min(pixels_near(shot, ESTIMATE_RGB), pixels_near(shot, MEASURED_RGB)) >= 1000 and workpiece >= 20
            and arm >= 500 and spectrogram_peak_shift_px(shot) >= 8 and depth_bar_pixels(shot) >= 150
            and any(f >= 0.2 for f in lane_lost_fractions(shot)))


def test_web_viewer_draws_forces_arm_rising_spectrogram_peak_lost_lane_and_depth_in_headless_chromium(
        chromium, tmp_path):
    with serve_web(log_dir=tmp_path / "logs") as viewer:
        stream_cell_recording(viewer.grpc_port, tmp_path)  # the server buffers it for the viewer that joins
        with headless_chromium(chromium, tmp_path / "chromium-profile", tmp_path / "logs") as devtools:
            shot = look(devtools, viewer, synthetic_dashboard_drawn, tmp_path, "web_viewer.png")

    where = tmp_path / "web_viewer.png"
    colours = len(shot.getcolors(1 << 20) or [])
    assert colours > 500, f"screenshot looks blank ({colours} colours): {where}"
    estimate, measured = pixels_near(shot, ESTIMATE_RGB), pixels_near(shot, MEASURED_RGB)
    assert min(estimate, measured) >= 1000, f"force series not drawn (estimate {estimate} px, measured {measured} px): {where}"
    workpiece, arm = scene_pixels(shot)
    assert workpiece >= 20 and arm >= 500, f"3D view: workpiece {workpiece} px, UR5 {arm} px: {where}"
    rise = spectrogram_peak_shift_px(shot)
    assert rise >= 8, f"the spectrogram's peak row does not rise with the tool speed ({rise:.1f} px): {where}"
    lanes = lane_lost_fractions(shot)
    assert lanes and lanes[0] >= 0.2 and all(f < 0.05 for f in lanes[1:]), (
        f"the lost audio service's lane (first) is not red, or another one is: red shares {lanes}: {where}")
    bars = depth_bar_pixels(shot)
    assert bars >= 150, f"no depth bars ({bars} px): {where}"


# ---------------------------------------------------------------------------- a real afrg up run

@dataclasses.dataclass
class KilledAudioRun:
    out: Path
    contact_s: float  # run time of the job's first contact
    killed_s: float   # run time of the last PSD frame the test saw before the kill
    up_log: str


def run_afrg_up_killing_audio(tmp_path: Path, timeout_s: float = 420.0) -> KilledAudioRun:
    """``afrg up`` (F/T feedback, a 4 s fixed-point job) with ``--external audio``: the test runs the
    audio service itself and kills it by PID once the PSD frames reach ``KILL_AFTER_CONTACT_S`` of
    run time past the job's contact. F/T feedback does not need the microphone, so the job goes on."""
    out, endpoint = tmp_path / "up", f"tcp/127.0.0.1:{free_port()}"
    up = ManagedProcess("afrg-up", afrg_argv("up", "--feedback", "ft", "--job", "fixed-point", "--duration-s", "4",
                                             "--external", "audio", "--router-listen", endpoint, "--out", str(out),
                                             "--timeout-s", str(timeout_s)), log_dir=tmp_path / "logs")
    audio = ManagedProcess("audio", service_argv("audio", UpOptions(), endpoint), log_dir=tmp_path / "logs")
    seen = {"contact_s": math.nan, "psd_s": -math.inf}
    lock = threading.Lock()

    def on_status(sample) -> None:
        msg = JobStatus.decode(sample.payload.to_bytes())
        with lock:
            if msg.state in ("contact", "grind") and math.isnan(seen["contact_s"]):
                seen["contact_s"] = msg.t

    def on_psd(sample) -> None:
        msg = PsdFrame.decode(sample.payload.to_bytes())
        with lock:
            seen["psd_s"] = max(seen["psd_s"], msg.t)

    def kill_due() -> bool:
        with lock:
            return seen["psd_s"] >= seen["contact_s"] + KILL_AFTER_CONTACT_S  # False while no contact (nan)

    session = None
    try:
        assert wait_for(lambda: "router endpoint" in up.output() or not up.alive(), 120.0, 0.1), up.output()
        session = open_session(ZenohSettings(connect=[endpoint]))
        subscribers = [session.declare_subscriber(KEYS.job_events, on_status),  # noqa: F841 (kept: a dropped
                       session.declare_subscriber(KEYS.audio_psd, on_psd)]      # subscriber is undeclared)
        assert wait_for(lambda: kill_due() or not up.alive() or not audio.alive(), timeout_s, 0.02), (
            f"the job never got {KILL_AFTER_CONTACT_S} s into contact:\n{up.output()[-3000:]}\n{audio.output()[-1500:]}")
        audio.kill()
        killed_s = seen["psd_s"]
        assert wait_for(lambda: not up.alive(), timeout_s, 0.2), f"afrg up did not finish:\n{up.output()[-3000:]}"
    finally:
        if session is not None:
            session.close()
        audio.stop(timeout_s=5.0)
        up.stop(timeout_s=30.0)
    assert (out / "run.rrd").exists(), up.output()[-3000:]
    return KilledAudioRun(out, seen["contact_s"], killed_s, up.output())


def recorded(recording: Path, entity: str, component: str) -> list[tuple[float, object]]:
    """``(run_time s, value)`` of one component of ``entity`` in ``recording``, in time order."""
    rows = []
    with warnings.catch_warnings():  # a FileSink's .rrd has no footer: the reader says so
        warnings.simplefilter("ignore")
        for chunk in rc.RrdReader(recording).stream():
            if chunk.entity_path == entity and not chunk.is_static:
                batch = chunk.to_record_batch()
                names = batch.schema.names
                if component in names:
                    times_ns = batch.column(names.index("run_time")).cast("int64").to_pylist()
                    rows += [(t_ns / 1e9, v) for t_ns, v in zip(times_ns, batch.column(names.index(component)).to_pylist())
                             if v is not None]
    return sorted(rows, key=lambda row: row[0])


def depth_abscissa_mm(recording: Path) -> np.ndarray:
    """The abscissa of the last ``depth/surface`` bar chart in ``recording``."""
    charts = recorded(recording, "/cell0/depth/surface", "BarChart:abscissa")
    assert charts, f"no depth profile in {recording}"
    return np.asarray(charts[-1][1][0]["buffer"], dtype=np.float64)


def real_dashboard_drawn(shot: Image.Image) -> bool:
    """The killed service's lane is red, the spectrogram's peak has fallen, the depth is drawn."""
    return (any(f >= 0.2 for f in lane_lost_fractions(shot)) and spectrogram_peak_shift_px(shot) <= -8
            and depth_bar_pixels(shot) >= 150)


@pytest.mark.timeout(1200)
def test_dashboard_of_a_real_afrg_up_run_shows_the_tool_slowing_the_killed_audio_lost_and_depth_in_mm(
        chromium, tmp_path):
    started = time.monotonic()
    run = run_afrg_up_killing_audio(tmp_path)
    ran_s = time.monotonic() - started
    assert "job" in run.up_log and "-> done" in run.up_log, run.up_log[-3000:]  # F/T feedback: the job went on

    geometry = CellGeometry()
    x_mm = depth_abscissa_mm(run.out / "run.rrd")
    start_mm, length_mm = geometry.workpiece_start_x_m * 1e3, geometry.workpiece_length_m * 1e3
    assert start_mm - 1.0 <= x_mm.min() and x_mm.max() <= start_mm + length_mm + 1.0, (
        f"depth abscissa {x_mm.min():.1f}..{x_mm.max():.1f} is not mm along the edge ({start_mm:.0f}..{start_mm + length_mm:.0f})")
    assert x_mm.max() - x_mm.min() == pytest.approx(length_mm, rel=0.02)

    lost_s = [t for t, text in recorded(run.out / "run.rrd", "/cell0/events", "TextLog:text")
              if text == ["service audio LOST"]]
    assert len(lost_s) == 1 and run.killed_s - 0.5 <= lost_s[0] <= run.killed_s + 3.0, (
        f"audio killed at run time {run.killed_s:.2f} s, recorded lost at {lost_s}")

    compact = optimized(run.out / "run.rrd", tmp_path / "run-optimized.rrd")
    with serve_web(compact, log_dir=tmp_path / "logs") as viewer:
        with headless_chromium(chromium, tmp_path / "chromium-profile", tmp_path / "logs") as devtools:
            shot = look(devtools, viewer, real_dashboard_drawn, tmp_path, "dashboard.png")
            if os.environ.get("AFRG_DASHBOARD_PNG"):  # the docs' screenshot: once every panel has settled
                settled, _, _ = watch(devtools, viewer, Settled(), DRAW_DEADLINE_S, poll_s=5.0, navigate=False)
                save_small_png(settled, Path(os.environ["AFRG_DASHBOARD_PNG"]))
    print(f"afrg up with the kill: {ran_s:.0f} s; in all {time.monotonic() - started:.0f} s")

    where = tmp_path / "dashboard.png"
    lanes = lane_lost_fractions(shot)
    # the lanes are sorted by path: health/audio/alive first
    assert len(lanes) >= 3 and lanes[0] >= 0.2 and all(f < 0.05 for f in lanes[1:]), (
        f"the killed audio service's lane (first) is not red, or another service's is: red shares {lanes}: {where}")
    fall = -spectrogram_peak_shift_px(shot)
    assert fall >= 8, f"the spectrogram's peak row does not fall as the loaded tool slows ({fall:.1f} px): {where}"
    bars = depth_bar_pixels(shot)
    assert bars >= 150, f"no depth bars ({bars} px): {where}"
