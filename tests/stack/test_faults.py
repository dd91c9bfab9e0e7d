"""Losing the estimator mid-job (SPEC §8): a network partition, then a killed process.

Each test runs a fixed-point job with acoustic feedback on the two-namespace cell
(netns_cell.py), cuts the estimator off when the driver reports the ``grind`` phase, and checks,
in simulated time (lock-step ticks, so wall-clock scheduling does not enter the bounds):

* the controller's retract (the ``retract`` JobStatus, published with the retract command of
  that tick) comes at most ``watchdog_periods`` after the last estimate received, both as the
  driver in the cell's namespace saw the estimates and as the controller itself reports the age;
* the true normal force (``ProcessTruth.fn_true_n``, every tick of the job) stays below the hard
  limit, and the tool is out of contact shortly after the retract;
* once the estimator is back, a new job runs to ``done`` with the same processes (PIDs).
"""

from __future__ import annotations

import re
import time

import pytest

from afrg_controller.config import ControllerSettings

pytestmark = pytest.mark.timeout(300)

SETTINGS = ControllerSettings()  # the services run with the default controller settings
#: Zenoh's default transport lease: a partition longer than this closes the sessions, so the
#: estimator must really reconnect (and be introduced to its peers again) afterwards
ZENOH_LEASE_S = 10.0
#: the tool leaves the work within this many periods of the retract (0.02 m/s upwards; the
#: contact's elastic indentation is a few µm)
LIFT_BOUND_PERIODS = 50


def _start_fault_job(cell, job_id: str):
    """A fixed-point job, returned once it has ground for a while (a grind progress event past 10 %).

    The job is long (8 s of grinding) so that the cut surely lands inside the grind phase; it ends
    at the fault anyway.
    """
    driver = cell.driver(job_id, job="fixed-point", force_n=3.0, point_m=0.03, duration_s=8.0)
    grinding = driver.wait(lambda r: r.get("event") == "status" and r.get("state") == "grind"
                           and r.get("progress", 0.0) > 0.1, timeout_s=240.0)
    assert grinding is not None, driver.proc.output()[-3000:]
    return driver


def _assert_safe_fault(final: dict, label: str) -> dict:
    """The job failed on stale feedback, within the watchdog bound, below the force limit."""
    assert final["state"] == "failed", final
    assert "stale" in final["reason"], final["reason"]
    states = final["states"]
    assert "grind" in states and states.index("grind") < len(states) - 1 - states[::-1].index("retract"), states
    watchdog = SETTINGS.watchdog_periods
    driver_delay = final["fault_tick"] - final["last_valid_estimate_tick"]
    age = re.search(r"\((\d+) periods old\)", final["reason"])
    assert age is not None, final["reason"]
    controller_delay = int(age.group(1))
    assert 1 <= controller_delay <= watchdog, final["reason"]
    # The driver is a second subscriber: each peer gets its own copy of an estimate, so the last
    # one in flight when the link went or the host died can reach the controller and not the
    # driver, or the reverse; one period is all that can differ between the two views.
    assert abs(driver_delay - controller_delay) <= 1, final
    assert 1 <= driver_delay <= watchdog + 1, final
    assert final["max_fn_true_n"] < SETTINGS.force_limit_n, final
    assert final["max_fn_true_n"] > 1.0, final  # it was grinding when the estimator went away
    assert final["lift_tick"] is not None and final["lift_tick"] - final["fault_tick"] <= LIFT_BOUND_PERIODS, final
    span = final["truth_last_tick"] - final["truth_first_tick"] + 1
    assert final["truth_count"] >= 0.95 * span, final
    print(f"\n{label}: retract {driver_delay} periods after the last estimate (controller: {controller_delay}), "
          f"out of contact {final['lift_tick'] - final['fault_tick']} periods later, "
          f"max true force {final['max_fn_true_n']:.2f} N")
    return {"delay_periods": driver_delay, "max_fn_true_n": final["max_fn_true_n"]}


def _assert_next_job_succeeds(cell, job_id: str, pids_before: dict[str, int]) -> None:
    final = cell.driver(job_id, job="fixed-point", force_n=3.0, point_m=0.06, duration_s=2.0,
                        ready_timeout_s=120.0).final(timeout_s=240.0)
    assert final["state"] == "done", final
    assert 1.0 < final["max_fn_true_n"] < SETTINGS.force_limit_n, final
    assert cell.pids() == pids_before and not cell.dead(), (cell.pids(), pids_before, cell.dead())


def test_cutting_the_link_mid_job_retracts_in_time_and_a_new_job_runs_once_it_is_back(netns_cell):
    pids = netns_cell.pids()
    driver = _start_fault_job(netns_cell, "fault-cut")
    netns_cell.set_link(False)
    cut_at = time.monotonic()
    try:
        final = driver.final(timeout_s=120.0)
        _assert_safe_fault(final, "link cut")
        time.sleep(max(0.0, cut_at + ZENOH_LEASE_S + 2.0 - time.monotonic()))
    finally:
        netns_cell.set_link(True)
    assert not netns_cell.dead(), netns_cell.dead()
    _assert_next_job_succeeds(netns_cell, "after-cut", pids)


def test_killing_the_estimator_mid_job_retracts_in_time_and_a_restarted_one_serves_the_next_job(netns_cell):
    others = {name: pid for name, pid in netns_cell.pids().items() if name != "estimator"}
    driver = _start_fault_job(netns_cell, "fault-kill")
    netns_cell.kill_estimator()
    final = driver.final(timeout_s=120.0)
    _assert_safe_fault(final, "estimator killed")
    assert netns_cell.pids() == others and not netns_cell.dead()
    netns_cell.restart_estimator()
    _assert_next_job_succeeds(netns_cell, "after-kill", netns_cell.pids())
