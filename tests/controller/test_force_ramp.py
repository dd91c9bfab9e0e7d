"""A job's ``ramp_s`` ramps the force target up from contact (the paper's "continuous" dataset mode)."""

from __future__ import annotations

import numpy as np


def _contact_trace(loop, steps: int = 3000):
    trace = loop.run(steps)
    assert loop.final_status().state == "done", loop.final_status().reason
    a = trace.arrays()
    in_contact = np.isin(a["phase"], ["contact", "grind"])
    return a["t_s"][in_contact] - a["t_s"][in_contact][0], a["fn_true_n"][in_contact]


def test_a_ramped_job_makes_the_force_follow_the_ramp_then_hold_the_target(plant_loop, make_request):
    loop = plant_loop()
    ramp_s, target = 4.0, 4.0
    start = loop.controller.settings.contact_threshold_n
    assert loop.request(make_request(job_id="r", target_force_n=target, ramp_s=ramp_s,
                                     duration_s=7.0)).state == "approach"
    t, f = _contact_trace(loop)
    # halfway up the ramp the force is near the ramp's value, far from the target
    mid = (t > 1.8) & (t < 2.2)
    assert abs(float(f[mid].mean()) - (start + (target - start) * 2.0 / ramp_s)) < 0.3
    # it rises monotonically (on 0.5 s means), never above the target, and then holds it
    means = [float(f[(t >= s) & (t < s + 0.5)].mean()) for s in np.arange(0.5, ramp_s, 0.5)]
    assert all(b > a for a, b in zip(means, means[1:]))
    assert abs(float(f[t > ramp_s + 1.5].mean()) - target) < 0.1
    assert float(f.max()) < target + 0.3


def test_the_ramp_is_named_in_every_event_and_the_metrics_skip_it(plant_loop, make_request):
    loop = plant_loop()
    loop.request(make_request(job_id="m", target_force_n=3.0, ramp_s=3.0, duration_s=6.0))
    _contact_trace(loop)
    events = [e for e in loop.trace.events if e.job_id == "m"]
    assert events and all(e.metrics.get("ramp_s") == 3.0 for e in events)
    # the steady-state window starts after the ramp: the ramp's low forces are not an error
    assert loop.final_status().metrics["steady_state_error_n"] < 0.05


def test_without_a_ramp_the_target_is_the_jobs_from_contact_on(plant_loop, make_request):
    loop = plant_loop()
    status = loop.request(make_request(job_id="n", target_force_n=3.0, duration_s=3.0))
    assert status.metrics["ramp_s"] == 0.0
    t, f = _contact_trace(loop)
    # the step response is up near the target within a second (a ramp would still be low)
    assert float(f[(t > 1.0) & (t < 1.5)].mean()) > 2.5
