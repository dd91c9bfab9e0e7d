"""Why the feedback is missing reaches the operator: an invalid estimate's reason is in the refusal."""

from __future__ import annotations

from afrg_controller.config import ControllerSettings
from afrg_controller.controller import Controller
from afrg_controller.harness import ClosedLoop
from afrg_controller.plant import SpringContactPlant


def test_a_job_refused_for_invalid_feedback_names_the_sources_reason(make_request):
    loop = ClosedLoop(Controller(ControllerSettings(feedback="acoustic"), 100.0), SpringContactPlant(substeps=4))
    c = Controller(ControllerSettings(feedback="acoustic"), 100.0)  # the loop's one has heard feedback
    q, dq = loop.obs.robot_state.q_rad, loop.obs.robot_state.dq_rad_s
    c.update_robot_state(0.0, q, dq)
    refused = c.handle_request(make_request(job_id="a", target_force_n=3.0), 0.0)
    assert refused.state == "refused" and "is its source running?" in refused.reason  # nothing heard
    reason = "peak 595.3 Hz outside the baseline curve range 250.0-577.6 Hz"
    assert not c.update_feedback(0.0, 0.4, valid=False, reason=reason)
    refused = c.handle_request(make_request(job_id="b", target_force_n=3.0), 0.0)
    assert refused.state == "refused" and reason in refused.reason and "marks it invalid" in refused.reason


def test_a_valid_sample_clears_the_reason_so_a_later_silence_is_not_blamed_on_an_old_invalid_one(make_request):
    c = Controller(ControllerSettings(feedback="acoustic"), 100.0)
    loop = ClosedLoop(Controller(ControllerSettings(feedback="acoustic"), 100.0), SpringContactPlant(substeps=4))
    c.update_robot_state(0.0, loop.obs.robot_state.q_rad, loop.obs.robot_state.dq_rad_s)
    assert not c.update_feedback(0.0, 0.0, valid=False, reason="frame stack filling")
    assert c.update_feedback(0.01, 0.4)
    c.update_robot_state(1.0, loop.obs.robot_state.q_rad, loop.obs.robot_state.dq_rad_s)
    refused = c.handle_request(make_request(job_id="a", target_force_n=3.0), 1.0)  # the source went silent
    assert refused.state == "refused" and "is its source running?" in refused.reason, refused.reason
    assert "frame stack filling" not in refused.reason
