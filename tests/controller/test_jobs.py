"""Job requests are validated before anything moves; refusals say why."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.parametrize("fields, reason", [
    (dict(job="fixed-point", target_force_n=-2.0), "negative"),
    (dict(job="fixed-point", target_force_n=7.5), "hard force limit"),
    (dict(job="fixed-point", target_force_n=7.0), "hard force limit"),
    (dict(job="fixed-point", target_force_n=0.2), "contact threshold"),
    (dict(job="trials", points_m=np.array([0.01, 0.2])), "not on the edge"),
    (dict(job="trials", points_m=np.array([-0.01])), "not on the edge"),
    (dict(job="trials"), "needs points_m"),
    (dict(job="line", length_m=0.2), "leaves the edge"),
    (dict(job="line", feed_rate_m_s=0.0), "feed_rate_m_s"),
    (dict(job="fixed-point", duration_s=0.0), "duration_s"),
    (dict(job="fixed-point", points_m=np.array([0.01, 0.02])), "one point"),
    (dict(job="fixed-point", duration_s=3.0, ramp_s=4.0), "never reach its target"),
    (dict(job="line", length_m=0.01, feed_rate_m_s=0.004, ramp_s=3.0), "never reach its target"),
])
def test_invalid_requests_are_refused_with_a_reason_and_the_arm_does_not_move(plant_loop, make_request,
                                                                             fields, reason):
    loop = plant_loop()
    q0 = np.array(loop.obs.robot_state.q_rad)
    status = loop.request(make_request(job_id="bad", **fields))
    assert status.state == "refused"
    assert reason in status.reason
    trace = loop.run(50, until=lambda _: False)
    assert np.all(np.array(trace.dq_cmd_rad_s) == 0.0)
    np.testing.assert_allclose(loop.obs.robot_state.q_rad, q0, atol=1e-12)
    assert loop.controller.job_status("bad", loop.obs.t).state == "refused"


def test_a_second_start_while_busy_is_refused_and_the_first_job_keeps_running(plant_loop, make_request):
    loop = plant_loop()
    assert loop.request(make_request(job_id="a", duration_s=1.0)).state == "approach"
    loop.run(5, until=lambda _: False)
    refused = loop.request(make_request(job_id="b"))
    assert refused.state == "refused" and "busy" in refused.reason
    assert loop.controller.job_status("a", loop.obs.t).state == "approach"


def test_start_is_refused_without_force_feedback(plant_loop, make_request):
    loop = plant_loop()
    loop.controller._feedback.t_s = -1.0  # as if no feedback ever arrived
    status = loop.request(make_request(job_id="x"))
    assert status.state == "refused" and "feedback" in status.reason


def test_stop_retracts_and_ends_stopped(plant_loop, make_request):
    loop = plant_loop()
    loop.request(make_request(job_id="s", duration_s=20.0))
    loop.run(2000, until=lambda lp: lp.controller.phase == "grind")
    assert loop.controller.phase == "grind"
    assert loop.request(make_request("stop", job_id="s")).state == "retract"
    trace = loop.run(1000)
    assert loop.final_status().state == "stopped"
    assert trace.fn_true_n[-1] == 0.0
    z_top = loop.controller.top_z
    assert trace.tcp_pos_m[-1][2] >= z_top + loop.controller.settings.safe_height_m - 1e-3


def test_trials_visit_every_point_for_every_repetition(plant_loop, make_request):
    loop = plant_loop()
    points = np.array([0.02, 0.06])
    status = loop.request(make_request(job_id="t", job="trials", points_m=points, repetitions=2,
                                       duration_s=1.5))
    assert status.state == "approach"
    trace = loop.run(20000)
    final = loop.final_status()
    assert final.state == "done", final.reason
    assert final.metrics["passes"] == 4.0
    a = trace.arrays()
    grind = a["phase"] == "grind"
    x_edge = a["tcp_pos_m"][grind][:, 0] - loop.controller.edge_x0
    # grinding happened at both points and nowhere else
    assert np.all(np.min(np.abs(x_edge[:, None] - points[None, :]), axis=1) < 5e-4)
    assert {round(float(x), 2) for x in x_edge} == {0.02, 0.06}
    # four separate contacts: the force returned to zero between them
    contacts = np.flatnonzero(np.diff((a["fn_true_n"] > 0).astype(int)) == 1)
    assert len(contacts) == 4
    for name in ("pass0_steady_state_error_n", "pass3_force_std_n"):
        assert name in final.metrics


def test_a_zero_target_means_the_configured_default(plant_loop, make_request):
    from afrg_controller.config import ControllerSettings

    loop = plant_loop(settings=ControllerSettings(target_force_n=2.5))
    loop.request(make_request(job_id="z", target_force_n=0.0, duration_s=3.0))
    assert loop.controller.job.target_force_n == 2.5
    loop.run(5000)
    final = loop.final_status()
    assert final.state == "done"
    assert abs(final.metrics["mean_force_n"] - 2.5) < 0.05
