"""``afrg bench stack``: the full stack as separate processes on loopback.

Three figures:

- **lock-step real-time factor** at 100 Hz: simulated seconds per wall second while a job runs
  (robot_sim's tick counter sampled over the run); with ``--pipelined`` also in pipelined
  lock-step (``time.feedback_delay_ticks = 1``), run right after, and the ratio of the two;
- **end-to-end latency**: from a PSD frame's arrival at an observer process to the arrival of
  the joint command of the same tick (the estimator and controller hops in between);
- with ``--cells N``: N cells grinding at once on one shared estimator, each cell's factor and
  their sum;
- **real-time missed periods** at 500 Hz: robot_sim's late-period count over a long real-time
  run (target < 0.1 % over 10 minutes: ``--realtime-s 600``).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path
import tempfile

from afrg_shared.bench import format_table, percentiles, report
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys, cell_of, cell_pattern, cells_key
from afrg_shared.messages import JobRequest
from afrg_shared.procs import free_port, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

from .launch import start_router, stop_all, wait_for_services
from .up import UpOptions, skipped_services, start_services, stop_children_on_sigterm

LOOP_SERVICES = ("robot_sim", "audio", "estimator", "controller")


def _start_stack(opts: UpOptions, logs: Path, services=LOOP_SERVICES):
    """The stack of every cell of ``opts``; returns the processes, a session and each cell's keys."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [start_router(endpoint, opts.cell, logs)]
    session = None
    try:
        services = [s for s in services if s not in skipped_services(opts)]
        procs += start_services(opts, endpoint, logs, services)
        session = open_session(ZenohSettings(connect=[endpoint]))
        cells = [CellKeys(c) for c in opts.cell_names]
        for keys in cells:
            wait_for_services(session, keys, services, procs, 180.0)
            # the figures read robot_sim's tick counter: wait until its stats carry it
            if "robot_sim" in services and not wait_for(
                    lambda: "ticks" in (query_stats(session, keys, "robot_sim", 0.5) or {}), 60.0, 0.2):
                raise RuntimeError("robot_sim's stats never reported its tick counter")
    except BaseException:
        stop_all(procs, session)
        raise
    return procs, session, cells


def lockstep(seconds: float, feedback: str, logs: Path, feedback_delay_ticks: int = 0, cells: int = 1) -> dict:
    """Lock-step on ``cells`` cells at once (one shared estimator): each cell's real-time factor,
    their mean and sum (``cells_per_realtime``: how many cells' worth of simulated time per wall
    second), and PSD frame -> joint command latency over every cell."""
    opts = UpOptions(feedback=feedback, job="fixed-point", duration_s=seconds + 30.0,
                     feedback_delay_ticks=feedback_delay_ticks, cells=cells)
    procs, session, cell_keys = _start_stack(opts, logs)
    try:
        psd_at: dict[tuple[str, int], float] = {}
        latency_us: list[float] = []
        lock = threading.Lock()

        def on_psd(sample):
            from afrg_shared.messages import PsdFrame
            tick = PsdFrame.decode(sample.payload.to_bytes()).tick
            with lock:
                psd_at[(cell_of(str(sample.key_expr)), tick)] = time.perf_counter()

        def on_cmd(sample):
            from afrg_shared.messages import JointCommand
            now = time.perf_counter()
            tick = JointCommand.decode(sample.payload.to_bytes()).tick
            with lock:
                start = psd_at.pop((cell_of(str(sample.key_expr)), tick), None)
                if start is not None:
                    latency_us.append((now - start) * 1e6)

        every = cell_pattern(opts.cell_names[0].rstrip("0123456789") + "*") if cells > 1 else opts.cell_names[0]
        subs = [session.declare_subscriber(cells_key(every, cell_keys[0].audio_psd), on_psd),
                session.declare_subscriber(cells_key(every, cell_keys[0].robot_command), on_cmd)]
        from afrg_controller.grind import request_job
        for keys in cell_keys:
            request_job(session, keys, JobRequest(seq=1, t=0.0, action="start", job_id="bench", job="fixed-point",
                                                  target_force_n=3.0, duration_s=seconds + 30.0), ready_timeout_s=30)
        time.sleep(2.0)  # past start-up and approach transients
        t0, ticks0 = time.monotonic(), [query_stats(session, k, "robot_sim")["ticks"] for k in cell_keys]
        time.sleep(seconds)
        t1, ticks1 = time.monotonic(), [query_stats(session, k, "robot_sim")["ticks"] for k in cell_keys]
        for s in subs:
            s.undeclare()
        per_cell = [(b - a) / opts.control_rate_hz / (t1 - t0) for a, b in zip(ticks0, ticks1)]
        return {"cells": cells, "realtime_factor": sum(per_cell) / cells, "per_cell_realtime_factor": per_cell,
                "cells_per_realtime": sum(per_cell), "latency_us": percentiles(latency_us)}
    finally:
        stop_all(procs, session)


def realtime(seconds: float, rate_hz: float, logs: Path) -> dict:
    opts = UpOptions(feedback="ft", realtime=True, control_rate_hz=rate_hz)
    procs, session, (keys,) = _start_stack(opts, logs, services=("robot_sim", "controller"))
    try:
        s0 = query_stats(session, keys, "robot_sim")
        time.sleep(seconds)
        s1 = query_stats(session, keys, "robot_sim")
        periods = s1["ticks"] - s0["ticks"]
        late = s1.get("late_periods", 0) - s0.get("late_periods", 0)
        return {"rate_hz": rate_hz, "seconds": seconds, "periods": periods, "late_periods": late,
                "missed_pct": 100.0 * late / periods if periods else float("nan")}
    finally:
        stop_all(procs, session)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg bench stack", description=__doc__.splitlines()[0])
    parser.add_argument("--lockstep-s", type=float, default=20.0, help="wall seconds of lock-step grinding")
    parser.add_argument("--feedback", default="acoustic", choices=("acoustic", "ft"))
    parser.add_argument("--realtime-s", type=float, default=60.0, help="wall seconds of the 500 Hz real-time run")
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--cells", type=int, default=1, metavar="N",
                        help="lock-step with N cells grinding at once on one shared estimator (afrg up --cells)")
    parser.add_argument("--pipelined", action="store_true",
                        help="also run the lock-step figures pipelined (time.feedback_delay_ticks = 1)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    stop_children_on_sigterm()
    logs = Path(tempfile.mkdtemp(prefix="afrg-bench-stack-"))
    ls = lockstep(args.lockstep_s, args.feedback, logs, cells=args.cells)
    pl = lockstep(args.lockstep_s, args.feedback, logs, feedback_delay_ticks=1, cells=args.cells) \
        if args.pipelined else None
    rt = realtime(args.realtime_s, args.rate_hz, logs) if args.realtime_s > 0 else None
    rows = [["lock-step real-time factor (100 Hz, %s feedback%s)" % (
                 args.feedback, f", mean of {args.cells} cells" if args.cells > 1 else ""),
             f"{ls['realtime_factor']:.2f}x", ">= 10x"],
            ["PSD frame -> joint command latency p50", f"{ls['latency_us']['p50'] / 1e3:.2f} ms", ""],
            ["PSD frame -> joint command latency p99", f"{ls['latency_us']['p99'] / 1e3:.2f} ms", ""]]
    if args.cells > 1:
        rows.append([f"cells' simulated seconds per wall second ({args.cells} cells)",
                     f"{ls['cells_per_realtime']:.2f}", ""])
    if pl:
        pl["speedup"] = pl["realtime_factor"] / ls["realtime_factor"]
        rows += [["pipelined lock-step real-time factor (feedback of tick i - 1)", f"{pl['realtime_factor']:.2f}x",
                  ""],
                 ["pipelined / serial", f"{pl['speedup']:.2f}x", ">= 1.5x"]]
    if rt:
        rows.append([f"real-time missed periods at {rt['rate_hz']:.0f} Hz over {rt['seconds']:.0f} s",
                     f"{rt['missed_pct']:.3f} % ({rt['late_periods']}/{rt['periods']})", "< 0.1 %"])
    report("stack", {"lockstep": ls, "pipelined": pl, "realtime": rt, "logs": str(logs)},
           format_table(["figure", "measured", "target"], rows), args.json)
    return 0
