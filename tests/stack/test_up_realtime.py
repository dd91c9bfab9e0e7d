"""``afrg up --realtime``: the whole cell on the wall clock, the README's real-time line.

Real time on this shared 2-core machine is what the lock-step tests cannot show: every service
is its own process, the estimate has to come back within the controller's real-time watchdog
(``controller.realtime_watchdog_periods`` = 4 periods, 40 ms at 100 Hz) every period, whatever
else the machine runs. Two things made that hold (docs/architecture.md, "Real time"): the loop's
services run under SCHED_FIFO (``time.realtime_priority``, set by ``afrg up --realtime``), and each
service freezes its start-up heap out of Python's garbage collector (a full collection in the
estimator took 120 ms and came ~13 s into every run).
"""

from __future__ import annotations

import json

import pytest

from afrg_controller.config import ControllerSettings
from prerequisites import missing_prerequisite
from up_process import run_afrg_up

WATCHDOG_MS = ControllerSettings().realtime_watchdog_periods * 10.0  # at the default 100 Hz


def _priority_available() -> str | None:
    import os

    try:
        os.sched_param(1)
        policy = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except (AttributeError, OSError) as exc:
        return f"SCHED_FIFO is not available to this user ({exc}); without it other work delays the loop"
    return None


@pytest.mark.timeout(600)
def test_a_real_time_line_job_finishes_with_every_estimate_inside_the_watchdog(stack_model, tmp_path):
    """README, Results: real-time `afrg up` (acoustic, 3 N) ends done; the true-force rise time
    is held within 0.35-1.0 s as in lock-step (0.70-0.79 s measured, 2026-12-17), and the largest
    gap between two valid estimates at the controller stays below the 40 ms watchdog (18.9-33.8
    ms measured at load average 8)."""
    reason = _priority_available()
    if reason:
        missing_prerequisite("real-time afrg up", reason)
    run = run_afrg_up(tmp_path, "--realtime", "--job", "line", "--length-m", "0.04", "--feedback", "acoustic",
                      "--target-force-n", "3", "--model", str(stack_model), "--timeout-s", "400")
    s = run.summary
    print(json.dumps({k: s.get(k) for k in ("job_state", "job_reason", "true_rise_time_s", "feedback_gap_p99_ms",
                                            "feedback_gap_max_ms", "missed_ticks", "ticks")}))
    logs = {p.stem: p.read_text() for p in (run.out / "logs").glob("*.log")}
    for service in ("robot_sim", "audio", "estimator", "controller"):
        assert "real-time priority: SCHED_FIFO 10" in logs[service], logs[service][-2000:]
    assert "real-time priority" not in logs["telemetry"]  # not in the loop's path
    assert s["mode"] == "realtime" and s["job_state"] == "done", s["job_reason"]
    assert s["feedback_gap_max_ms"] is not None and s["feedback_gap_max_ms"] < WATCHDOG_MS
    assert 0.35 <= s["true_rise_time_s"] <= 1.0
    assert s["true_steady_state_error_n"] <= 0.05 and s["max_true_force_n"] < 7.0
