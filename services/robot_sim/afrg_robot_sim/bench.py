"""``afrg bench sim``: simulated seconds per wall second of the in-process cell, audio on.

The disc is first put on the work at 4 N (not timed); the timed part steps the cell at f_c with
the arm holding still in contact, so the contact, removal, wear, F/T and microphone models all
run. Three figures: the bare step (audio rendered, messages not built), the step plus building
all four messages of the tick (what the service publishes), and the microphone's share.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from afrg_shared.bench import format_table, report


def _measure(cell, seconds: float, build_messages: bool) -> tuple[float, float]:
    """Wall and CPU seconds for ``seconds`` of simulation (CPU time is the fairer figure on a
    machine shared with other jobs)."""
    zero = np.zeros(6)
    n = int(round(seconds * cell.control_rate_hz))
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(n):
        obs = cell.step(zero)
        if build_messages:
            obs.messages()
    return time.perf_counter() - start, time.process_time() - cpu_start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="afrg bench sim", description=__doc__)
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per figure")
    parser.add_argument("--rate", type=float, default=100.0, help="control rate f_c (Hz)")
    parser.add_argument("--material", default="aa6061", choices=("aa6061", "sus304"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    from .cell import Scenario, SimulatedCell
    from .drive import FixedPointDriver

    cell = SimulatedCell(Scenario(material=args.material, seed=1), control_rate_hz=args.rate)
    driver = FixedPointDriver(cell, target_force_n=4.0)
    obs = driver.run(3.0)
    fn_start = obs.truth.fn_true_n
    bare_s, bare_cpu_s = _measure(cell, args.seconds, build_messages=False)
    full_s, full_cpu_s = _measure(cell, args.seconds, build_messages=True)
    fn_end = cell.process.fn

    mic = cell.microphone
    k = cell.n_substeps + 1
    omega, power, force = np.full(k, 2500.0), np.full(k, 50.0), np.full(k, 4.0)
    n_ticks = int(round(args.seconds * args.rate))
    n_samples = int(round(cell.sample_rate_hz / args.rate))
    start = time.perf_counter()
    for _ in range(n_ticks):
        mic.render(omega, power, force, n_samples)
    mic_s = time.perf_counter() - start
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")

    figures = {
        "control_rate_hz": args.rate,
        "simulated_s": args.seconds,
        "realtime_factor_step": args.seconds / bare_s,
        "realtime_factor_step_and_messages": args.seconds / full_s,
        "realtime_factor_step_cpu": args.seconds / bare_cpu_s,
        "realtime_factor_step_and_messages_cpu": args.seconds / full_cpu_s,
        "load_average_1min": load,
        "us_per_tick_step": bare_s / n_ticks * 1e6,
        "us_per_tick_step_and_messages": full_s / n_ticks * 1e6,
        "us_per_tick_microphone": mic_s / n_ticks * 1e6,
        "contact_force_n": [fn_start, fn_end],
        "target_realtime_factor": 50.0,
    }
    rows = [
        ["step (audio on)", f"{figures['us_per_tick_step']:.0f}", f"{figures['realtime_factor_step']:.1f}x",
         f"{figures['realtime_factor_step_cpu']:.1f}x"],
        ["step + 4 messages", f"{figures['us_per_tick_step_and_messages']:.0f}",
         f"{figures['realtime_factor_step_and_messages']:.1f}x",
         f"{figures['realtime_factor_step_and_messages_cpu']:.1f}x"],
        ["of which microphone", f"{figures['us_per_tick_microphone']:.0f}", "", ""],
    ]
    table = format_table(["in-process, f_c = %g Hz, in contact" % args.rate, "us/tick (wall)",
                          "sim s / wall s", "sim s / CPU s"], rows)
    report("sim", figures, table + f"\ntarget: >= 50x real time; load average {load:.1f} on this machine",
           args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
