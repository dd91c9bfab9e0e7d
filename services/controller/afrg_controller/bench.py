"""``afrg bench controller``: cost of one controller step (kinematics + law + safety).

Runs a fixed-point job against the kinematic spring-contact plant and times only
``Controller.step`` (plus the input updates a service does per tick), per phase.
"""

from __future__ import annotations

import argparse
import time

from afrg_shared.bench import format_table, percentiles, report
from afrg_shared.messages import JobRequest

from .config import ControllerSettings
from .controller import Controller
from .plant import SpringContactPlant


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg bench controller", description=__doc__)
    parser.add_argument("--rate", type=float, default=100.0, help="control rate f_c (Hz)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds in contact (simulated)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    controller = Controller(ControllerSettings(), args.rate)
    plant = SpringContactPlant(control_rate_hz=args.rate, substeps=2)
    obs = plant.reset()

    def feed(o) -> None:
        controller.update_robot_state(o.t, o.robot_state.q_rad, o.robot_state.dq_rad_s)
        controller.update_feedback(o.t, o.wrench.normal_force_n)
        controller.update_measured_force(o.t, o.wrench.normal_force_n)

    feed(obs)
    controller.start_job(JobRequest(seq=0, t=0.0, action="start", job="fixed-point", target_force_n=3.0,
                                    duration_s=args.duration), obs.t)
    per_phase: dict[str, list[float]] = {}
    all_us: list[float] = []
    tick_us: list[float] = []
    while controller.busy and obs.tick < 100_000:
        t0 = time.perf_counter()
        feed(obs)
        t1 = time.perf_counter()
        out = controller.step(obs.t)
        t2 = time.perf_counter()
        controller.drain_events()
        t3 = time.perf_counter()
        step_us = (t2 - t1) * 1e6
        per_phase.setdefault(out.phase, []).append(step_us)
        all_us.append(step_us)
        tick_us.append((t3 - t0) * 1e6)
        obs = plant.step(out.dq_rad_s)
    rows = []
    figures = {"rate_hz": args.rate, "step_us": percentiles(all_us), "tick_us": percentiles(tick_us),
               "phases": {}}
    for phase, samples in [("tick (inputs+step)", tick_us), ("step, all", all_us), *per_phase.items()]:
        p = percentiles(samples)
        if phase in per_phase:
            figures["phases"][phase] = p
        rows.append([phase, p["n"], p["p50"], p["p99"], p["mean"]])
    report("controller", figures, format_table(["phase", "steps", "p50 µs", "p99 µs", "mean µs"], rows), args.json)
    return 0
