"""Safety layer in closed loop: lost or corrupt inputs retract within 3 control periods and the
true normal force never exceeds the hard limit. Runs on the test plant and on the simulator."""

from __future__ import annotations

import math

import numpy as np

from afrg_controller.config import ControllerSettings
from afrg_controller.harness import Delivery

LIMIT_N = 7.0


def _grind_then(loop, make_request, deliver, *, target_n=3.0, grind_ticks=60, after_ticks=400):
    """Start a fixed-point job, grind ``grind_ticks`` periods, then apply ``deliver``."""
    assert loop.request(make_request(job_id="j", target_force_n=target_n, duration_s=30.0)).state == "approach"
    loop.run(3000, until=lambda lp: lp.controller.phase == "grind")
    assert loop.controller.phase == "grind", "never reached the grind phase"
    loop.run(grind_ticks, until=lambda _: False)
    fault_tick = loop.obs.tick  # first observation affected by the fault
    start = len(loop.trace.t_s)
    loop.run(after_ticks, deliver=lambda obs, d: deliver(obs, d) if obs.tick >= fault_tick else d)
    return start


def _assert_retracted_within_3_periods(loop, start):
    tr = loop.trace
    phases = tr.phase[start:start + 3]
    assert "retract" in phases, f"phases after the fault: {tr.phase[start:start + 5]}"
    up = [v[2] > 0 for v in tr.tcp_vel_cmd_m_s[start:start + 3]]
    assert any(up), "the command does not move the tool away from the work within 3 periods"
    assert max(tr.fn_true_n) < LIMIT_N
    assert tr.fn_true_n[-1] == 0.0  # really off the work at the end
    assert np.all(np.isfinite(np.array(tr.dq_cmd_rad_s)))
    final = loop.final_status()
    assert final is not None and final.state == "failed"
    return final


def test_feedback_lost_mid_job_retracts_within_3_periods(any_loop, make_request):
    loop = any_loop()
    start = _grind_then(loop, make_request, lambda obs, d: Delivery(True, None, d.measured_n))
    final = _assert_retracted_within_3_periods(loop, start)
    assert "stale" in final.reason and "feedback" in final.reason


def test_robot_state_lost_mid_job_retracts_within_3_periods(any_loop, make_request):
    loop = any_loop()
    start = _grind_then(loop, make_request, lambda obs, d: Delivery(False, d.feedback_n, d.measured_n))
    final = _assert_retracted_within_3_periods(loop, start)
    assert "robot state" in final.reason


def test_nan_feedback_is_rejected_and_retracts(any_loop, make_request):
    loop = any_loop()
    start = _grind_then(loop, make_request, lambda obs, d: Delivery(True, math.nan, d.measured_n))
    _assert_retracted_within_3_periods(loop, start)
    assert loop.controller.counters["rejected_feedback"] > 0


def test_nan_robot_state_is_rejected(plant_loop):
    loop = plant_loop()
    before = loop.controller.counters["rejected_robot_state"]
    assert not loop.controller.update_robot_state(0.0, [math.nan] * 6)
    assert not loop.controller.update_robot_state(0.0, [0.0] * 5)
    assert loop.controller.counters["rejected_robot_state"] == before + 2


def test_feedback_that_underestimates_is_caught_by_the_hard_limit_on_the_measured_force(any_loop, make_request):
    # an estimator reading half the true force drives the true force towards 2 x 4 N = 8 N;
    # the measured wrench must trip the limit before the true force reaches 7 N
    loop = any_loop()
    start = _grind_then(loop, make_request, lambda obs, d: Delivery(True, 0.5 * d.measured_n, d.measured_n),
                        target_n=4.0, grind_ticks=10, after_ticks=1500)
    tr = loop.trace
    assert max(tr.fn_true_n[start:]) > 5.0  # the fault did push harder
    assert max(tr.fn_true_n) < LIMIT_N
    final = loop.final_status()
    assert final.state == "failed" and "hard limit" in final.reason


def test_tcp_never_goes_below_the_depth_limit_when_the_force_does_not_build_up(plant_loop, make_request):
    # a feedback that stays low however deep the tool goes: the workspace depth limit stops it
    settings = ControllerSettings(max_depth_m=0.001)
    loop = plant_loop(settings=settings, contact_stiffness_n_m=200.0)  # very soft: force stays low
    assert loop.request(make_request(job_id="d", duration_s=30.0)).state == "approach"
    loop.run(20000)
    final = loop.final_status()
    assert final.state == "failed" and ("workspace" in final.reason or "no contact" in final.reason)
    z = np.array(loop.trace.tcp_pos_m)[:, 2]
    assert z.min() > loop.controller.top_z - 0.001 - 2e-4
