"""The optional target-force profile (the dataset's "continuous" mode ramps the target)."""

from __future__ import annotations

import numpy as np


def _ramp(ramp_s: float, start_n: float):
    return lambda t, target: start_n + (target - start_n) * min(1.0, max(t, 0.0) / ramp_s)


def test_a_ramp_profile_makes_the_force_follow_the_ramp_then_hold_the_target(plant_loop, make_request):
    loop = plant_loop()
    ramp_s, target = 4.0, 4.0
    loop.controller.target_force_profile = _ramp(ramp_s, 0.5)
    assert loop.request(make_request(job_id="r", target_force_n=target, duration_s=7.0)).state == "approach"
    trace = loop.run(3000)
    assert loop.final_status().state == "done", loop.final_status().reason
    a = trace.arrays()
    in_contact = np.isin(a["phase"], ["contact", "grind"])
    t = a["t_s"][in_contact] - a["t_s"][in_contact][0]
    f = a["fn_true_n"][in_contact]
    # halfway up the ramp the force is near the ramp's value, far from the target
    mid = (t > 1.8) & (t < 2.2)
    expected_mid = 0.5 + (target - 0.5) * 2.0 / ramp_s
    assert abs(float(f[mid].mean()) - expected_mid) < 0.3
    # it rises monotonically (on 0.5 s means) and then holds the target
    means = [float(f[(t >= s) & (t < s + 0.5)].mean()) for s in np.arange(0.5, ramp_s, 0.5)]
    assert all(b > a_ for a_, b in zip(means, means[1:]))
    assert abs(float(f[t > ramp_s + 1.5].mean()) - target) < 0.1


def test_a_profile_cannot_ask_for_more_than_the_job_target(plant_loop, make_request):
    loop = plant_loop()
    loop.controller.target_force_profile = lambda t, target: 3.0 * target  # would exceed the hard limit
    assert loop.request(make_request(job_id="c", target_force_n=2.0, duration_s=4.0)).state == "approach"
    trace = loop.run(3000)
    assert loop.final_status().state == "done", loop.final_status().reason
    a = trace.arrays()
    grind = a["phase"] == "grind"
    assert abs(float(a["fn_true_n"][grind][-100:].mean()) - 2.0) < 0.1
    assert float(a["fn_true_n"].max()) < 3.0


def test_without_a_profile_the_target_is_the_jobs_from_contact_on(plant_loop, make_request):
    loop = plant_loop()
    assert loop.controller.target_force_profile is None
    loop.request(make_request(job_id="n", target_force_n=3.0, duration_s=3.0))
    trace = loop.run(3000)
    a = trace.arrays()
    in_contact = np.isin(a["phase"], ["contact", "grind"])
    t = a["t_s"][in_contact] - a["t_s"][in_contact][0]
    # the step response is up near the target within a second (a ramp would still be low)
    assert float(a["fn_true_n"][in_contact][(t > 1.0) & (t < 1.5)].mean()) > 2.5
