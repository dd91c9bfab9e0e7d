"""The estimator on another host: a grinding job with acoustic feedback across a network link.

The "hosts" are two network namespaces joined by a veth pair (see netns_cell.py); the estimator
runs alone in one, the router, simulator, audio service, controller and the job driver in the
other. Every estimate the controller acts on has crossed the link.
"""

from __future__ import annotations

import subprocess

import pytest

from afrg_controller.config import ControllerSettings

pytestmark = pytest.mark.timeout(300)


def _namespace_of(pid: int) -> str:
    return subprocess.run(["ip", "netns", "identify", str(pid)], capture_output=True, text=True,
                          check=True).stdout.strip()


def test_the_estimator_runs_alone_behind_a_link_the_root_namespace_does_not_see(netns_cell):
    placement = {name: _namespace_of(pid) for name, pid in netns_cell.pids().items()}
    assert placement.pop("estimator") == netns_cell.est_ns
    assert set(placement.values()) == {netns_cell.cell_ns}
    for dev in (netns_cell.cell_if, netns_cell.est_if):
        root = subprocess.run(["ip", "link", "show", "dev", dev], capture_output=True, text=True)
        assert root.returncode != 0, f"{dev} is visible in the root namespace"


def test_a_line_job_with_acoustic_feedback_succeeds_across_the_link(netns_cell):
    driver = netns_cell.driver("mh-line", job="line", force_n=3.0, point_m=0.02, length_m=0.01,
                               feed_rate_m_s=0.004)
    final = driver.final(timeout_s=240.0)
    assert not netns_cell.dead(), netns_cell.dead()
    assert final["state"] == "done", final
    for phase in ("approach", "contact", "grind", "retract"):
        assert phase in final["states"], final["states"]
    # the tool really pressed on the work (an estimator that hallucinates contact in the air would
    # pass the job with zero force), and never beyond the hard limit
    limit = ControllerSettings().force_limit_n
    assert 1.0 < final["max_fn_true_n"] < limit
    # the controller closed the loop on the estimates from the other namespace
    assert final["metrics"]["feedback_steady_state_error_n"] < 0.3
    assert final["metrics"]["window_s"] > 0.5
    span = final["truth_last_tick"] - final["truth_first_tick"] + 1
    assert final["truth_count"] >= 0.95 * span  # the force check saw (nearly) every tick
