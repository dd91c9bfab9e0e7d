"""The ``calibrate`` job kind: ramped and stepped passes over 1-7 N, each pass its own target."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_controller.config import ControllerSettings
from afrg_controller.jobs import (CALIBRATION_HIGH_N, CALIBRATION_LOW_N, CALIBRATION_RAMP_PASSES,
                                  CALIBRATION_STEP_PASSES, plan_job)


def _request(make_request, **fields):
    return make_request(job_id="cal", job="calibrate", target_force_n=0.0, duration_s=60.0, **fields)


def test_the_plan_spans_one_to_seven_newtons_in_the_contact_budget_at_distinct_points(make_request):
    plan = plan_job(_request(make_request), ControllerSettings(force_limit_n=9.0), "cal")
    assert len(plan.passes) == CALIBRATION_RAMP_PASSES + CALIBRATION_STEP_PASSES
    assert plan.total_grind_s == pytest.approx(60.0)
    targets = [plan.target_of(p) for p in plan.passes]
    ramps = [plan.ramp_of(p) for p in plan.passes]
    assert min(targets) == CALIBRATION_LOW_N and max(targets) == CALIBRATION_HIGH_N
    assert sum(r > 0 for r in ramps) == CALIBRATION_RAMP_PASSES
    assert all(r < p.grind_s for r, p in zip(ramps, plan.passes))
    points = [p.start_m for p in plan.passes]
    assert len(set(points)) == len(points)  # no pass grinds into another's groove


def test_a_calibration_above_the_hard_limit_is_refused_naming_the_limit(plant_loop, make_request):
    loop = plant_loop()  # the default 7 N limit: a 7 N top force is not below it
    status = loop.request(_request(make_request))
    assert status.state == "refused" and "hard force limit" in status.reason


def test_a_calibration_with_its_own_ramp_is_refused(make_request):
    from afrg_controller.jobs import JobRefused

    with pytest.raises(JobRefused, match="ramp_s"):
        plan_job(_request(make_request, ramp_s=2.0), ControllerSettings(force_limit_n=9.0), "cal")


def test_each_pass_reaches_its_own_target_and_names_it_in_its_events(plant_loop, make_request):
    loop = plant_loop(settings=ControllerSettings(force_limit_n=9.0))
    assert loop.request(make_request(job_id="cal", job="calibrate", target_force_n=5.0, duration_s=16.0,
                                     points_m=np.array([0.02, 0.05]))).state == "approach"
    trace = loop.run(40000)
    final = loop.final_status()
    assert final.state == "done", final.reason
    plan_targets = np.linspace(CALIBRATION_LOW_N, 5.0, CALIBRATION_STEP_PASSES)
    events = [e for e in loop.trace.events if e.job_id == "cal"]
    announced = {round(e.metrics["target_force_n"], 3) for e in events if e.state == "approach"}
    assert announced == {round(float(f), 3) for f in plan_targets} | {5.0}
    a = trace.arrays()
    grind = a["phase"] == "grind"
    # the true force visits both ends of the range
    assert float(np.percentile(a["fn_true_n"][grind], 2)) < CALIBRATION_LOW_N + 0.3
    assert float(a["fn_true_n"][grind].max()) > 4.8
    assert final.metrics["passes"] == CALIBRATION_RAMP_PASSES + CALIBRATION_STEP_PASSES
