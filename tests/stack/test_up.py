"""``afrg up``, the README's main command: the whole cell, one job, summary, report, recording.

Run as a user runs it (a separate ``afrg up`` process), with a short fixed-point job so the
test stays around a minute: every service starts as its own process, the job runs with
acoustic feedback on the model, the three outputs are written and every process it started is
gone when it exits.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from up_process import run_afrg_up

SUMMARY_FIELDS = ("feedback", "target_force_n", "steady_state_error_n", "force_std_n", "rise_time_s",
                  "overshoot_pct", "max_true_force_n", "estimate_rmse_n", "mean_depth_mm", "realtime_factor",
                  "ticks", "missed_ticks")


def processes_mentioning(text: str) -> list[int]:
    """PIDs of live processes whose command line contains ``text``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            pids.append(int(entry.name))
    return pids


@pytest.mark.timeout(600)
def test_afrg_up_grinds_with_acoustic_feedback_writes_its_outputs_and_stops_every_process(stack_model, tmp_path):
    run = run_afrg_up(tmp_path, "--job", "fixed-point", "--duration-s", "4", "--feedback", "acoustic",
                      "--target-force-n", "3", "--model", str(stack_model), "--timeout-s", "400")
    summary, log, out, endpoint = run.summary, run.log, run.out, run.endpoint
    assert f"router endpoint {endpoint}" in log
    missing = [k for k in SUMMARY_FIELDS if k not in summary]
    assert not missing, missing
    assert summary["feedback"] == "acoustic" and summary["job_state"] == "done"
    assert summary["ticks"] > 300 and summary["missed_ticks"] == 0
    assert summary["max_true_force_n"] < 7.0
    # the pass starts at contact, so the force still has to rise to the target inside it
    assert summary["rise_time_s"] > 0.0
    assert summary["steady_state_error_n"] < 0.5 and summary["force_std_n"] < 0.5
    assert math.isfinite(summary["estimate_rmse_n"]) and summary["estimate_rmse_n"] < 0.6
    assert summary["mean_depth_mm"] > 0.0 and summary["realtime_factor"] > 0.0
    assert (out / "report.png").stat().st_size > 10_000
    assert (out / "run.rrd").stat().st_size > 10_000
    for line in ("steady-state error", "rise time", "estimate RMSE"):
        assert line in log
    # every service was started with the router endpoint on its command line
    assert processes_mentioning(endpoint) == []
