"""A full job with robot_sim swapped out for robot_ur: router + ``afrg robot-ur`` (fake backend: kinematic
arm, spring contact, NetFT server on loopback, all behind the real driver and RDT client) +
``afrg controller`` (F/T feedback), every one its own process, real time, over Zenoh. A 3 N fixed-point
job submitted with ``afrg grind`` completes, the fake F/T sensor shows the contact force at the
target, and ``afrg up``'s stream recorder records the run with no change (it needs only the keys)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from afrg_shared.cell import CellGeometry
from afrg_shared.config import ZenohSettings
from afrg_stack.recorder import StreamRecorder, summarize
from afrg_shared.keys import CellKeys
from afrg_shared.messages import JobStatus, Wrench
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

pytestmark = pytest.mark.timeout(180)

KEYS = CellKeys("cell0")
REALTIME = 'time.mode="realtime"'
TARGET_N = 3.0
#: Watchdogs in controller periods (10 ms). The defaults (controller 4, robot_ur 3) are for a cell
#: PC of its own; on this 2-core machine shared with other test runs a process is now and then
#: descheduled for 50 ms, which would fail the job with no fault injected. The behaviour under
#: the defaults is covered by tests/robot_ur/test_arm_driver.py on a manual clock.
LOADED_MACHINE_SET = ("controller.realtime_watchdog_periods=10", "robot_ur.arm.stale_command_periods=10")


def test_a_fixed_point_job_through_the_job_api_completes_on_robot_ur_at_the_target_force(endpoint, processes):
    t0 = time.monotonic()
    router = processes.start("router", afrg_argv("router", "--listen", endpoint))
    assert wait_for(lambda: "router listening" in router.output() or not router.alive(), 60.0), router.output()
    robot = processes.start("robot_ur", afrg_argv("robot-ur", "--connect", endpoint, "--backend", "fake",
                                                  "--set", REALTIME, "--set", LOADED_MACHINE_SET[1]))
    controller = processes.start("controller", afrg_argv("controller", "--connect", endpoint, "--feedback", "ft",
                                                         "--set", REALTIME, "--set", LOADED_MACHINE_SET[0]))
    session = open_session(ZenohSettings(connect=[endpoint]))
    recorder = StreamRecorder(session, KEYS)  # afrg up's recorder, unchanged: it needs only the keys
    measured: list[tuple[float, float]] = []
    phases: list[tuple[float, str]] = []
    subs = [session.declare_subscriber(KEYS.force_measured, lambda s: measured.append(
                (time.monotonic(), Wrench.decode(s.payload.to_bytes()).normal_force_n))),
            session.declare_subscriber(KEYS.job_events, lambda s: phases.append(
                (time.monotonic(), JobStatus.decode(s.payload.to_bytes()).state)))]
    try:
        grind = processes.start("grind", afrg_argv("grind", "fixed-point", "--connect", endpoint, "--force",
                                                   str(TARGET_N), "--duration", "3",
                                                   "--wait-ready", "60", "--timeout", "90", "--json"))
        assert wait_for(lambda: not grind.alive(), timeout_s=150.0), grind.output()
        out = grind.output()
        logs = "\n".join(f"--- {p.name}\n{p.output()[-1500:]}" for p in (robot, controller))
        assert grind.popen.returncode == 0, out + logs
        result = json.loads(out[out.index("{"):])
        assert result["state"] == "done", result
        metrics = result["metrics"]
        assert metrics["evaluated_on_measured"] == 1.0  # the metrics are on the (fake) F/T sensor
        assert abs(metrics["mean_force_n"] - TARGET_N) < 0.25, metrics
        assert metrics["steady_state_error_n"] < 0.25 and metrics["force_std_n"] < 0.3, metrics
        assert metrics["max_force_n"] < 7.0, metrics
        # the F/T stream as any subscriber sees it: at the target while grinding, ~0 before contact
        grind_t = next(t for t, state in phases if state == "grind")
        end_t = next(t for t, state in phases if state in ("retract", "done") and t > grind_t)
        during = np.array([f for t, f in measured if grind_t + 1.0 <= t <= end_t])
        contact_t = next(t for t, state in phases if state == "contact")
        before = np.array([f for t, f in measured if t < contact_t - 0.3])  # in the air
        assert during.size > 100 and abs(float(np.median(during)) - TARGET_N) < 0.25, during
        assert before.size > 50 and abs(float(np.median(before))) < 0.1  # tared, weight compensated
        geometry = CellGeometry()
        summary = summarize(recorder.trace, result["job_id"], TARGET_N, geometry.workpiece_start_x_m,
                            geometry.workpiece_length_m)
        assert summary["ticks"] > 500 and abs(summary["steady_state_error_n"]) < 0.25, summary
        assert recorder.trace.invalid == 0
        stats = query_stats(session, KEYS, "robot_ur")
        assert stats is not None and stats["backend"] == "fake" and stats["rate_hz"] == 125.0
        arm, netft = stats["arm"], stats["netft"]
        assert arm["interface_errors"] == 0 and arm["speedj_calls"] > 500 and arm["fault"] == ""
        assert netft["lost"] == 0 and netft["out_of_order"] == 0 and netft["tared"]
        print(f"\nrobot_ur full job: {time.monotonic() - t0:.1f} s wall, mean {metrics['mean_force_n']:.3f} N, "
              f"SSE {metrics['steady_state_error_n']:.3f} N, std {metrics['force_std_n']:.3f} N, "
              f"stale stops {arm['stale_stops']}, late periods {arm['late_periods']}, "
              f"rate-limited {arm['rate_limited']}, clamped {arm['clamped']}")
    finally:
        recorder.close()
        for sub in subs:
            sub.undeclare()
        session.close()
    assert robot.alive() and controller.alive()
    assert robot.stop() == 0  # SIGTERM: a clean stop (speedStop + stopScript) and exit code 0
    assert "stopped at tick" in robot.output()
