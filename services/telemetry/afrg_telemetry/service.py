"""Telemetry bridge service: subscribes to the key space of one cell or several (``telemetry.cells``,
a glob such as ``cell*``) and streams it to rerun, each cell under ``/<cell>/``.

Besides the messages it records each service's liveliness (alive / lost) and polls every live
service's stats queryable each ``telemetry.stats_poll_s`` for message rates, invalid and dropped
counts and lock-step misses (see :mod:`afrg_telemetry.bridge`).

Sinks (any combination): a ``.rrd`` file, a running viewer or relay (``rr.connect_grpc``), and a
relay of our own for remote viewers (the rerun binary with ``--serve-grpc``, bound to
``telemetry.serve_bind``, loopback by default).
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import zenoh

from afrg_shared.config import ConfigError, RuntimeSettings, section, setting
from afrg_shared.keys import CellKeys, cell_pattern, cells_key
from afrg_shared.procs import ManagedProcess
from afrg_shared.runtime import Service, query_stats

from .bridge import RunClock, TelemetryLogger, blueprint


@dataclass(frozen=True)
class TelemetrySettings:
    save_path: str = setting("", help="write the recording to this .rrd file")
    connect_url: str = setting("", help="stream to a viewer/relay, e.g. rerun+http://127.0.0.1:9876/proxy")
    serve_port: int = setting(0, lo=0, hi=65535, help="start a rerun relay on this port (0 = off)")
    serve_bind: str = setting("127.0.0.1", help="address the relay binds to")
    stats_poll_s: float = setting(2.0, lo=0.1, hi=60.0)
    throttle_hz: float = setting(20.0, lo=1.0, hi=1000.0)
    cells: str = setting("", help="cells to record: a name or a glob such as 'cell*' (empty: this service's cell)")
    window_s: float = setting(4.0, lo=0.5, hi=60.0, help="width of the rolling spectrogram (s of the run)")


@dataclass(frozen=True)
class TelemetryConfig(RuntimeSettings):
    telemetry: TelemetrySettings = section(TelemetrySettings)


def telemetry_keys(keys) -> list[str]:
    """The streams the bridge records."""
    return [keys.audio_psd, keys.force_estimate, keys.force_measured, keys.robot_state, keys.process_truth,
            keys.job_events, keys.tool_free_speed, keys.force_arm, keys.tool_disc]


def cell_keys(pattern: str) -> list[str]:
    """:func:`telemetry_keys` of every cell ``pattern`` (a :func:`cell_pattern`) matches."""
    return [cells_key(pattern, key) for key in telemetry_keys(CellKeys("CELL"))]


class Cells:
    """One :class:`TelemetryLogger` per cell, made when the cell's first message or token arrives;
    the blueprint is sent again whenever a cell joins.

    Parameters
    ----------
    rec
        The recording every cell is logged to.
    make
        ``make(cell, robot)`` builds the logger of a cell (``robot``: it is the first cell, the
        one whose arm is drawn).
    """

    def __init__(self, rec: rr.RecordingStream, make) -> None:
        self.rec = rec
        self._make = make
        self.loggers: dict[str, TelemetryLogger] = {}

    def __getitem__(self, cell: str) -> TelemetryLogger:
        logger = self.loggers.get(cell)
        if logger is None:
            logger = self.loggers[cell] = self._make(cell, not self.loggers)
            logger.log_static_scene(send_blueprint=False)
            robot = next(c for c, lg in self.loggers.items() if lg.robot)
            self.rec.send_blueprint(blueprint(sorted(self.loggers), robot_cell=robot))
        return logger

    @property
    def logged(self) -> int:
        return sum(lg.logged for lg in self.loggers.values())


def rerun_binary() -> str:
    """The real rerun executable (not the Python wrapper), so it can be stopped by PID."""
    try:
        import rerun_cli

        candidate = Path(rerun_cli.__file__).with_name("rerun")
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the rerun binary is not installed (pip install rerun-sdk)")
    return found


def start_relay(port: int, bind: str) -> ManagedProcess:
    relay = ManagedProcess("rerun-relay", [rerun_binary(), "--serve-grpc", "--bind", bind, "--port", str(port)])
    return relay


def main(config: TelemetryConfig) -> int:
    tcfg = config.telemetry
    rec = rr.RecordingStream("afrg", recording_id=f"afrg-{config.cell}")
    sinks = []
    relay = None
    if tcfg.save_path:
        Path(tcfg.save_path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(tcfg.save_path))
    if tcfg.connect_url:
        sinks.append(rr.GrpcSink(tcfg.connect_url))
    if tcfg.serve_port:
        relay = start_relay(tcfg.serve_port, tcfg.serve_bind)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{tcfg.serve_port}/proxy"))
    if not sinks:
        print("afrg telemetry: nothing to do: set telemetry.save_path, connect_url or serve_port",
              file=sys.stderr)
        return 2
    rec.set_sinks(*sinks)
    try:
        pattern = cell_pattern(tcfg.cells or config.cell)
    except ValueError as exc:
        raise ConfigError(f"telemetry.cells = {tcfg.cells!r}: {exc}") from None
    lockstep = config.time.mode == "lockstep"

    def make(cell: str, robot: bool) -> TelemetryLogger:
        clock = RunClock(0.0 if lockstep else None, config.time.control_rate_hz)
        return TelemetryLogger(rec, cell=cell, throttle_hz=tcfg.throttle_hz, window_s=tcfg.window_s, clock=clock,
                               robot=robot)

    cells = Cells(rec, make)
    lock = threading.Lock()  # rerun's time cursor is per thread; keep set_time + log together
    seen: set[tuple[str, str]] = set()  # (cell, service) with a live token
    try:
        with Service("telemetry", config) as svc:
            if not tcfg.cells:
                with lock:
                    cells[config.cell]  # the blueprint is there before the first message

            def on_message(key: str, msg) -> None:
                with lock:
                    cells[key.split("/")[1]].log(key, msg)

            def on_health(sample: zenoh.Sample) -> None:
                parts = str(sample.key_expr).split("/")  # afrg/<cell>/health/<service>
                if len(parts) != 4:
                    return
                cell, name = parts[1], parts[3]
                alive = sample.kind == zenoh.SampleKind.PUT
                if not alive and (cell, name) == (config.cell, "telemetry"):
                    return  # our own token, going as we stop: not a lost service
                with lock:
                    (seen.add if alive else seen.discard)((cell, name))
                    cells[cell].log_health(name, alive)

            # Raw audio and joint commands are the heaviest streams and show nothing a plot needs
            # (the PSD and the robot state carry their effect); skipping them keeps the bridge
            # from competing with the control loop for CPU.
            for key in cell_keys(pattern):
                svc.subscribe_any(key, on_message)
            svc.session.liveliness().declare_subscriber(f"afrg/{pattern}/health/*", on_health, history=True)
            svc.add_stats("logged", lambda: cells.logged)
            svc.add_stats("cells", lambda: sorted(cells.loggers))
            svc.log.info("streaming afrg/%s to %s", pattern, ", ".join(
                filter(None, [tcfg.save_path, tcfg.connect_url,
                              f"relay on {tcfg.serve_bind}:{tcfg.serve_port}" if tcfg.serve_port else ""])))
            while not svc.wait(tcfg.stats_poll_s):
                with lock:
                    polled = sorted(seen)
                for cell, name in polled:
                    if (cell, name) == (config.cell, "telemetry"):
                        continue
                    stats = query_stats(svc.session, CellKeys(cell), name, timeout_s=0.5)
                    if stats:
                        with lock:
                            cells[cell].log_stats(name, stats, time.monotonic())
    finally:
        rec.flush()
        rec.disconnect()
        if relay is not None:
            relay.stop()
    return 0
