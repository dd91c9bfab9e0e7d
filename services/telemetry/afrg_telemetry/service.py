"""Telemetry bridge service: subscribes to the cell's key space and streams it to rerun.

Sinks (any combination): a ``.rrd`` file, a running viewer or relay (``rr.connect_grpc``), and a
relay of our own for remote viewers (the rerun binary with ``--serve-grpc``, bound to
``telemetry.serve_bind``, loopback by default).
"""

from __future__ import annotations

import shutil
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import zenoh

from afrg_shared.config import RuntimeSettings, section, setting
from afrg_shared.procs import ManagedProcess
from afrg_shared.runtime import Service, query_stats

from .bridge import TelemetryLogger


@dataclass(frozen=True)
class TelemetrySettings:
    save_path: str = setting("", help="write the recording to this .rrd file")
    connect_url: str = setting("", help="stream to a viewer/relay, e.g. rerun+http://127.0.0.1:9876/proxy")
    serve_port: int = setting(0, lo=0, hi=65535, help="start a rerun relay on this port (0 = off)")
    serve_bind: str = setting("127.0.0.1", help="address the relay binds to")
    stats_poll_s: float = setting(2.0, lo=0.1, hi=60.0)
    throttle_hz: float = setting(20.0, lo=1.0, hi=1000.0)


@dataclass(frozen=True)
class TelemetryConfig(RuntimeSettings):
    telemetry: TelemetrySettings = section(TelemetrySettings)


def telemetry_keys(keys) -> list[str]:
    """The streams the bridge records."""
    return [keys.audio_psd, keys.force_estimate, keys.force_measured, keys.robot_state, keys.process_truth,
            keys.job_events]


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
    logger = TelemetryLogger(rec, throttle_hz=tcfg.throttle_hz)
    logger.log_static_scene()
    lock = threading.Lock()  # rerun's time cursor is per thread; keep set_time + log together
    seen: set[str] = set()
    try:
        with Service("telemetry", config) as svc:
            def on_message(key: str, msg) -> None:
                with lock:
                    logger.log(key, msg)

            def on_health(sample: zenoh.Sample) -> None:
                name = str(sample.key_expr).rsplit("/", 1)[-1]
                alive = sample.kind == zenoh.SampleKind.PUT
                (seen.add if alive else seen.discard)(name)
                with lock:
                    logger.log_health(name, alive)

            # Raw audio and joint commands are the heaviest streams and show nothing a plot needs
            # (the PSD and the robot state carry their effect); skipping them keeps the bridge
            # from competing with the control loop for CPU.
            for key in telemetry_keys(svc.keys):
                svc.subscribe_any(key, on_message)
            svc.session.liveliness().declare_subscriber(svc.keys.health_all, on_health, history=True)
            svc.add_stats("logged", lambda: logger.logged)
            svc.log.info("streaming %s to %s", svc.keys.root, ", ".join(
                filter(None, [tcfg.save_path, tcfg.connect_url,
                              f"relay on {tcfg.serve_bind}:{tcfg.serve_port}" if tcfg.serve_port else ""])))
            while not svc.wait(tcfg.stats_poll_s):
                for name in sorted(seen - {"telemetry"}):
                    stats = query_stats(svc.session, svc.keys, name, timeout_s=0.5)
                    if stats:
                        with lock:
                            logger.log_stats(name, stats)
    finally:
        rec.flush()
        rec.disconnect()
        if relay is not None:
            relay.stop()
    return 0
