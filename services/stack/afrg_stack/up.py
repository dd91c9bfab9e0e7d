"""``afrg up``: the whole cell on loopback, one grinding job, a summary and a report.

Starts the router and every service as a separate process (``afrg router``, ``robot-sim``,
``audio``, ``estimator``, ``controller``, ``telemetry``), submits a job through the
controller's job API, waits for its result, writes ``OUT/summary.json``, ``OUT/report.png`` and
the rerun recording ``OUT/run.rrd``, then stops every process by PID. Any service can instead be
an already running one (``--external NAME``): it must join the router endpoint printed at
start (or given with ``--router-listen``).

With ``--cells N`` it runs N simulated cells side by side (``cell0`` .. ``cell<N-1>``, named after
``--cell``), each with its own robot_sim, audio and controller, one estimator for all of them
(``afrg estimator --cells``) and one telemetry bridge recording every cell; every cell grinds the
same job at once. ``summary.json`` then holds ``cells``, one summary per cell with the keys of a
single cell's (the top-level keys are the first cell's, as with one cell);
``report.png`` is the first cell's, ``report-<cell>.png`` each other's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from afrg_controller.grind import request_job
from afrg_shared.cell import CellGeometry
from afrg_shared.cli import Command
from afrg_shared.config import ConfigError, ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import FEEDBACK_SOURCES, JobRequest
from afrg_shared.procs import ManagedProcess, afrg_argv, free_port
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

from .launch import start_router, stop_all, wait_for_services
from .recorder import StreamRecorder, plot_report, summarize

SERVICES = ("robot_sim", "audio", "estimator", "controller", "telemetry")
#: Services of which one process serves every cell (the others run once per cell).
SHARED_SERVICES = ("estimator", "telemetry")
TERMINAL_STATES = {"done", "failed", "refused", "stopped"}


@dataclass(frozen=True)
class UpOptions:
    feedback: str = "acoustic"
    job: str = "line"
    target_force_n: float = 3.0
    duration_s: float = 20.0
    length_m: float = 0.06
    feed_rate_m_s: float = 0.002
    scenario: str | None = None
    seed: int | None = None
    realtime: bool = False
    control_rate_hz: float = 100.0
    out: Path = Path("out/up")
    rerun_connect: str | None = None
    router_listen: str | None = None
    model: str | None = None
    cell: str = "cell0"
    external: tuple[str, ...] = ()
    service_listen: str | None = None
    timeout_s: float = 900.0
    free_speed: bool = False
    no_ft: bool = False  # a simulated cell without F/T sensor (robot_sim.scenario.ft_sensor.enabled = false)
    cells: int = 1  # simulated cells side by side, sharing one estimator
    feedback_delay_ticks: int = 0  # 1: pipelined lock-step (command i uses the feedback of tick i - 1)
    realtime_priority: int = 10  # real time: SCHED_FIFO priority of the loop's services (0: normal scheduler)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK_SOURCES:
            raise ConfigError(f"feedback = {self.feedback!r} is not one of {list(FEEDBACK_SOURCES)}")
        if self.no_ft and self.feedback == "ft":
            raise ConfigError("--no-ft (robot_sim.scenario.ft_sensor.enabled = false) cannot run with --feedback ft: "
                              "a cell without F/T sensor has no force/measured to close the loop on; use "
                              "--feedback acoustic or baseline")
        if self.job not in ("line", "fixed-point"):
            raise ConfigError(f"job = {self.job!r} is not one of ['line', 'fixed-point']")
        if not (0.0 < self.target_force_n <= 7.0):
            raise ConfigError(f"target_force_n = {self.target_force_n} is out of range (0, 7.0]")
        for name in self.external:
            if name not in SERVICES:
                raise ConfigError(f"external = {name!r} is not one of {list(SERVICES)}")
        if self.feedback_delay_ticks not in (0, 1):
            raise ConfigError(f"feedback_delay_ticks = {self.feedback_delay_ticks} must be 0 or 1")
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority = {self.realtime_priority} is out of range [0, 99]")
        if not 1 <= self.cells <= 64:
            raise ConfigError(f"cells = {self.cells} is out of range [1, 64]")
        CellKeys(self.cell)  # a legal cell name
        if self.cells > 1 and self.external:
            raise ConfigError("--external runs with one cell only (--cells 1)")

    @property
    def cell_names(self) -> tuple[str, ...]:
        """The cells of the run: ``cell`` alone, or N cells named after it (``cell0`` .. ``cellN-1``)."""
        if self.cells == 1:
            return (self.cell,)
        prefix = self.cell.rstrip("0123456789") or self.cell
        return tuple(f"{prefix}{i}" for i in range(self.cells))


#: The services in the control loop's path: in real time they run at ``--realtime-priority``.
LOOP_SERVICES = ("robot_sim", "audio", "estimator", "controller")


def service_argv(name: str, opts: UpOptions, endpoint: str, cell: str | None = None) -> list[str]:
    """The command line that runs service ``name`` for ``cell`` (default: the first) of this run."""
    common = ["--connect", endpoint, "--cell", cell or opts.cell_names[0],
              *(["--listen", opts.service_listen] if opts.service_listen else []),
              "--set", f'time.mode="{"realtime" if opts.realtime else "lockstep"}"',
              "--set", f"time.control_rate_hz={opts.control_rate_hz}",
              *(["--set", f"time.feedback_delay_ticks={opts.feedback_delay_ticks}"] if opts.feedback_delay_ticks else [])]
    if opts.realtime and opts.realtime_priority and name in LOOP_SERVICES:
        common += ["--set", f"time.realtime_priority={opts.realtime_priority}"]
    if name == "robot_sim":
        extra = ["--scenario", opts.scenario] if opts.scenario else []
        if opts.seed is not None:
            extra += ["--set", f"robot_sim.scenario.seed={opts.seed}"]
        if opts.no_ft:
            extra += ["--set", "robot_sim.scenario.ft_sensor.enabled=false"]
        return afrg_argv("robot-sim", *common, *extra)
    if name == "audio":
        extra = (["--set", "audio.free_speed.measure=true", "--set", "audio.free_speed.correct=true"]
                 if opts.free_speed else [])
        return afrg_argv("audio", "--source", "sim", *common, *extra)
    if name == "estimator":
        kind = "baseline" if opts.feedback == "baseline" else "psdregnet"
        extra = ["--kind", kind] + (["--model", opts.model] if opts.model else [])
        if opts.cells > 1:
            extra += ["--cells", ",".join(opts.cell_names)]
        return afrg_argv("estimator", *common, *extra)
    if name == "controller":
        return afrg_argv("controller", *common, "--set", f'controller.feedback="{opts.feedback}"')
    if name == "telemetry":
        extra = ["--save", str(opts.out / "run.rrd")]
        if opts.cells > 1:
            extra += ["--set", f'telemetry.cells="{opts.cell_names[0].rstrip("0123456789")}*"']
        if opts.rerun_connect:
            extra += ["--rerun-connect", opts.rerun_connect]
        return afrg_argv("telemetry", *common, *extra)
    raise KeyError(name)


def skipped_services(opts: UpOptions) -> set[str]:
    """Services this run does without: with F/T feedback and no model, nothing to estimate."""
    if opts.feedback == "ft" and opts.model is None and not default_model_available():
        return {"estimator"}
    return set()


def with_scenario_ft(opts: UpOptions) -> UpOptions:
    """``opts`` with ``no_ft`` set when the scenario file itself has ``ft_sensor.enabled =
    false`` (then ``--feedback ft`` is refused as with ``--no-ft``); a scenario that cannot be
    read here is left to robot_sim to report."""
    if opts.no_ft or not opts.scenario or "robot_sim" in opts.external:
        return opts
    try:
        from afrg_robot_sim.cell import load_scenario

        has_ft = load_scenario(opts.scenario).ft_sensor.enabled
    except (ImportError, ConfigError, OSError):
        return opts
    if has_ft:
        return opts
    if opts.feedback == "ft":
        raise ConfigError(f"the scenario {opts.scenario} has ft_sensor.enabled = false: --feedback ft needs the "
                          "F/T sensor; use --feedback acoustic or baseline")
    return dataclasses.replace(opts, no_ft=True)


def default_model_available() -> bool:
    try:
        from afrg_estimator.modelfile import default_model_path
    except ImportError:
        return False
    path = default_model_path()
    return path is not None and Path(path).exists()


def health_name(service: str) -> str:
    return service


def start_services(opts: UpOptions, endpoint: str, logs: Path, services) -> list[ManagedProcess]:
    """Start ``services`` (less :func:`skipped_services`) for every cell of the run: the shared
    ones once, the others once per cell (named ``NAME-CELL`` when there are several cells)."""
    skipped = skipped_services(opts)
    cells = opts.cell_names
    procs = []
    for name in [s for s in services if s not in skipped]:
        for cell in cells[:1] if name in SHARED_SERVICES else cells:
            label = name if opts.cells == 1 else f"{name}-{cell}"
            procs.append(ManagedProcess(label, service_argv(name, opts, endpoint, cell), log_dir=logs))
    return procs


def run(opts: UpOptions) -> dict:
    """Run the stack and one job per cell; return the summary (also written to ``opts.out``)."""
    opts = with_scenario_ft(opts)
    opts.out.mkdir(parents=True, exist_ok=True)
    endpoint = opts.router_listen or f"tcp/127.0.0.1:{free_port()}"
    cells = opts.cell_names
    logs = opts.out / "logs"
    procs: list[ManagedProcess] = []
    print(f"afrg up: router endpoint {endpoint}  (outside Zenoh clients can join with --connect {endpoint})")
    session = None
    try:
        procs.append(start_router(endpoint, cells[0], logs))
        session = open_session(ZenohSettings(connect=[endpoint]))
        skipped = skipped_services(opts)
        procs += start_services(opts, endpoint, logs, [s for s in SERVICES if s not in opts.external])
        for cell in cells:  # the shared services hold a token on every cell they serve
            wanted = {health_name(s) for s in SERVICES if s not in skipped and (s != "telemetry" or cell == cells[0])}
            alive = wait_for_services(session, CellKeys(cell), wanted, procs, 180.0)
        print(f"afrg up: services ready{f' on {len(cells)} cells' if len(cells) > 1 else ''}: "
              f"{', '.join(sorted(alive))}")
        runs = [CellRun(session, opts, cell) for cell in cells]
        for cell_run in runs:
            cell_run.start()
        summaries = [cell_run.finish(session, endpoint) for cell_run in runs]
        summary = {**summaries[0], "cells": summaries}
        (opts.out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        for cell_run, cell_summary in zip(runs, summaries):
            name = "report.png" if cell_run is runs[0] else f"report-{cell_run.cell}.png"
            plot_report(cell_run.recorder.trace, cell_summary, opts.out / name)
        return summary
    finally:
        stop_all(procs, session)


class CellRun:
    """One cell's job in a run: submitted, recorded, summarised."""

    def __init__(self, session, opts: UpOptions, cell: str) -> None:
        self.opts = opts
        self.cell = cell
        self.keys = CellKeys(cell)
        self.recorder = StreamRecorder(session, self.keys)
        self.session = session
        self.job_id = ""
        self.wall0 = 0.0

    def start(self) -> None:
        opts = self.opts
        self.job_id = f"up-{int(time.time())}-{self.cell}" if opts.cells > 1 else f"up-{int(time.time())}"
        request = JobRequest(seq=1, t=0.0, action="start", job_id=self.job_id, job=opts.job,
                             target_force_n=opts.target_force_n, duration_s=opts.duration_s,
                             length_m=opts.length_m, feed_rate_m_s=opts.feed_rate_m_s)
        reply = request_job(self.session, self.keys, request, ready_timeout_s=30.0)
        if reply.state in ("refused", "failed"):
            raise RuntimeError(f"job refused{f' on {self.cell}' if opts.cells > 1 else ''}: {reply.reason}")
        print(f"afrg up: job {self.job_id} ({opts.job}, {opts.target_force_n} N, {opts.feedback} feedback"
              f"{', no F/T sensor' if opts.no_ft else ''}) {reply.state}")
        self.wall0 = time.monotonic()

    def finish(self, session, endpoint: str) -> dict:
        """Wait for the job's end; the cell's summary."""
        opts = self.opts
        # An accepted job is never refused later: a "refused" event for this id is an earlier
        # attempt made while the stack was still starting (request_job asked again).
        final = self.recorder.wait_for_status(self.job_id, TERMINAL_STATES - {"refused"}, opts.timeout_s)
        wall = time.monotonic() - self.wall0
        self.recorder.close()
        if final is None:
            raise RuntimeError(f"job {self.job_id} did not finish within {opts.timeout_s} s")
        geometry = CellGeometry()
        trace = self.recorder.trace
        summary = summarize(trace, self.job_id, opts.target_force_n, geometry.workpiece_start_x_m,
                            geometry.workpiece_length_m)
        sim_stats = query_stats(session, self.keys, health_name("robot_sim")) or {}
        gaps = ((query_stats(session, self.keys, health_name("controller")) or {}).get("controller") or {}).get(
            "feedback_gaps") or {}
        times = sorted(trace.t_of_tick.values())
        sim_span = (times[-1] - times[0]) if len(times) > 1 else 0.0
        summary.update({
            "cell": self.cell,
            "feedback": opts.feedback,
            # false: no F/T sensor (--no-ft), the force metrics are the true_* keys
            "ft_sensor": not opts.no_ft,
            "job": opts.job,
            "job_state": final.state,
            "job_reason": final.reason,
            "seed": opts.seed,
            "mode": "realtime" if opts.realtime else "lockstep",
            "feedback_delay_ticks": opts.feedback_delay_ticks,
            "realtime_factor": sim_span / wall if wall > 0 else float("nan"),
            "wall_time_s": wall,
            # lock-step: ticks whose command did not come in time; real time: late periods
            "missed_ticks": int(sim_stats.get("lockstep_misses", 0)) + int(sim_stats.get("late_periods", 0)),
            "invalid_messages": trace.invalid,
            # wall-clock gaps between valid feedback samples at the controller (real time: what the
            # watchdog, controller.realtime_watchdog_periods, trips on)
            "feedback_gap_p99_ms": gaps.get("p99_ms"),
            "feedback_gap_max_ms": gaps.get("max_ms"),
            "router_endpoint": endpoint,
        })
        return summary


def stop_children_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit so ``finally`` blocks stop every child process by PID."""
    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} ms"


def format_summary(s: dict) -> str:
    if s.get("measured_ticks", 1):
        measured = [
            ("steady-state error", f"{s['steady_state_error_n']:.3f} N"),
            ("force std", f"{s['force_std_n']:.3f} N"),
            ("rise time", f"{s['rise_time_s']:.2f} s"), ("overshoot", f"{s['overshoot_pct']:.1f} %")]
        estimate = ("estimate RMSE", f"{s['estimate_rmse_n']:.3f} N over {s['estimate_pairs']} pairs")
    else:  # no F/T sensor: the F/T rows would be NaN; the figures are the true force's
        measured = [("F/T force", "none (no F/T sensor): metrics on the true force"),
                    ("rise time (true force)", f"{s['true_rise_time_s']:.2f} s"),
                    ("overshoot (true force)", f"{s['true_overshoot_pct']:.1f} %")]
        estimate = ("estimate RMSE (true force)", f"{s['estimate_true_rmse_n']:.3f} N")
    rows = [
        ("feedback", s["feedback"]), ("job", f"{s['job']} -> {s['job_state']} {s['job_reason']}".strip()),
        ("target force", f"{s['target_force_n']:.2f} N"),
        *measured,
        ("steady-state error (true force)", f"{s['true_steady_state_error_n']:.3f} N"),
        ("force std (true force)", f"{s['true_force_std_n']:.3f} N"),
        ("max true force", f"{s['max_true_force_n']:.2f} N"),
        estimate,
        ("mean depth", f"{s['mean_depth_mm']:.3f} mm"),
        ("real-time factor", f"{s['realtime_factor']:.1f}x ({s['mode']})"),
        ("ticks / missed", f"{s['ticks']} / {s['missed_ticks']}"),
        ("feedback gap p99/max", f"{_ms(s.get('feedback_gap_p99_ms'))} / {_ms(s.get('feedback_gap_max_ms'))}"),
    ]
    return "\n".join(f"  {k:<20} {v}" for k, v in rows)


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="afrg up", description=__doc__.splitlines()[0])
    p.add_argument("--feedback", choices=FEEDBACK_SOURCES, default="acoustic")
    p.add_argument("--job", choices=("line", "fixed-point"), default="line")
    p.add_argument("--target-force-n", type=float, default=3.0)
    p.add_argument("--duration-s", type=float, default=20.0, help="fixed-point grinding time")
    p.add_argument("--length-m", type=float, default=0.06, help="line length along the edge")
    p.add_argument("--feed-rate-m-s", type=float, default=0.002)
    p.add_argument("--scenario", metavar="FILE", help="simulated cell scenario (TOML)")
    p.add_argument("--seed", type=int, help="scenario seed (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="wall-clock time instead of lock-step")
    p.add_argument("--realtime-priority", type=int, default=UpOptions.realtime_priority, metavar="P",
                   help="real time: the loop's services run under SCHED_FIFO at P (time.realtime_priority; "
                        "0: the normal scheduler; without CAP_SYS_NICE they warn and run normally)")
    p.add_argument("--control-rate-hz", type=float, default=100.0)
    p.add_argument("--out", type=Path, default=Path("out/up"))
    p.add_argument("--rerun-connect", metavar="URL", help="also stream to a rerun viewer/relay")
    p.add_argument("--router-listen", metavar="ENDPOINT", help="router endpoint (default: a free loopback port)")
    p.add_argument("--model", metavar="FILE", help="PSDRegNet model file (default: the shipped one)")
    p.add_argument("--cell", default="cell0")
    p.add_argument("--cells", type=int, default=1, metavar="N",
                   help="N simulated cells side by side (cell0..cellN-1), one shared estimator")
    p.add_argument("--feedback-delay-ticks", type=int, default=0, choices=(0, 1),
                   help="1: pipelined lock-step, command i uses the feedback of tick i - 1 (time.feedback_delay_ticks)")
    p.add_argument("--service-listen", metavar="ENDPOINT",
                   help="where the started services listen for peer links (default an ephemeral loopback "
                        "port; across hosts give an address the other hosts reach, e.g. tcp/10.0.0.5:0)")
    p.add_argument("--external", action="append", default=[], choices=SERVICES,
                   help="do not start this service: an instance running elsewhere joins the router")
    p.add_argument("--timeout-s", type=float, default=900.0)
    p.add_argument("--no-ft", action="store_true",
                   help="a simulated cell without F/T sensor (robot_sim.scenario.ft_sensor.enabled = false): no "
                        "force/measured; acoustic or baseline feedback only, metrics on the true force")
    p.add_argument("--free-speed", action="store_true",
                   help="encode the PSD relative to the tool's free-running speed (audio.free_speed, docs/audio.md)")
    a = p.parse_args(argv)
    opts = UpOptions(feedback=a.feedback, job=a.job, target_force_n=a.target_force_n, duration_s=a.duration_s,
                     length_m=a.length_m, feed_rate_m_s=a.feed_rate_m_s, scenario=a.scenario, seed=a.seed,
                     realtime=a.realtime, control_rate_hz=a.control_rate_hz, out=a.out,
                     rerun_connect=a.rerun_connect, router_listen=a.router_listen, model=a.model, cell=a.cell,
                     external=tuple(a.external), service_listen=a.service_listen, timeout_s=a.timeout_s,
                     free_speed=a.free_speed, no_ft=a.no_ft, cells=a.cells,
                     feedback_delay_ticks=a.feedback_delay_ticks, realtime_priority=a.realtime_priority)
    stop_children_on_sigterm()
    try:
        summary = run(opts)
    except RuntimeError as exc:
        print(f"afrg up: {exc}", file=sys.stderr)
        return 1
    for cell_summary in summary["cells"]:
        print("afrg up: summary" + (f" of {cell_summary['cell']}" if opts.cells > 1 else ""))
        print(format_summary(cell_summary))
    print(f"afrg up: wrote {opts.out / 'summary.json'}, {opts.out / 'report.png'}, {opts.out / 'run.rrd'}")
    return 0 if all(c["job_state"] == "done" for c in summary["cells"]) else 1


COMMAND = Command("run the whole cell on loopback and one grinding job (summary, report, rerun recording)", _run)
