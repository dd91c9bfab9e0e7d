"""controller.regulate and the disc-life input (issue 17 items 4-5), on the core."""

from __future__ import annotations

import dataclasses

import pytest

from afrg_controller.config import ControllerConfig, ControllerSettings
from afrg_controller.controller import Controller
from afrg_shared.config import ConfigError, load_config


def test_regulate_is_validated_at_load():
    cfg = load_config(ControllerConfig, overrides=['controller.regulate="force"'], env={})
    assert cfg.controller.regulate == "force"
    with pytest.raises(ConfigError, match="regulate"):
        load_config(ControllerConfig, overrides=['controller.regulate="torque"'], env={})


def test_the_disc_state_sets_the_force_scale_clipped_and_announces_replace_once():
    ctl = Controller(dataclasses.replace(ControllerSettings(), feedback="acoustic", regulate="force"), 100.0)
    ctl.update_disc(1.0, mu_predicted=0.44, mu_new=0.55)
    assert ctl.disc_force_scale == pytest.approx(1.25)
    ctl.update_disc(1.1, mu_predicted=0.1, mu_new=0.55)  # a model gone wrong cannot push 5.5x
    assert ctl.disc_force_scale == pytest.approx(1.6)
    ctl.update_disc(1.2, mu_predicted=float("nan"), mu_new=0.55)
    assert ctl.counters["rejected_disc"] == 1 and ctl.disc_force_scale == pytest.approx(1.6)
    assert ctl.drain_events() == []
    ctl.update_disc(2.0, mu_predicted=0.4, mu_new=0.55, replace=True, life_used=0.71)
    ctl.update_disc(2.1, mu_predicted=0.4, mu_new=0.55, replace=True, life_used=0.72)
    events = ctl.drain_events()
    assert len(events) == 1 and events[0].reason.startswith("replace disc")
    assert events[0].metrics["disc_life_used"] == pytest.approx(0.71)
    ctl.update_disc(3.0, mu_predicted=0.55, mu_new=0.55, replace=False)  # a new disc (afrg disc replaced)
    ctl.update_disc(9.0, mu_predicted=0.4, mu_new=0.55, replace=True, life_used=0.7)
    assert len(ctl.drain_events()) == 1  # worn out again: announced again


def test_a_scale_below_one_does_not_hide_the_hard_limit():
    """mu_predicted above mu_new (a wrong wear model, a stray DiscState) scales the feedback down
    to 1/1.6; the hard limit still sees the unscaled reading, so the true force stays under it."""
    from afrg_controller.harness import ClosedLoop
    from afrg_robot_sim.cell import Scenario, SimulatedCell
    from afrg_robot_sim.ft_sensor import FtSensorSettings
    from afrg_shared.messages import JobRequest

    settings = dataclasses.replace(ControllerSettings(), feedback="acoustic", regulate="force",
                                   arm_force_limit_n=1e3, arm_disagreement_n=1e3)  # the limit alone
    ctl = Controller(settings, 100.0)
    ctl.update_disc(0.0, mu_predicted=0.9, mu_new=0.55)
    assert ctl.disc_force_scale == pytest.approx(1 / 1.6)
    cell = SimulatedCell(Scenario(seed=3, ft_sensor=FtSensorSettings(enabled=False)), 100.0)
    loop = ClosedLoop(ctl, cell, feedback=lambda obs: obs.truth.fn_true_n)  # a perfect estimate
    loop.run(30, until=lambda _: False)
    reply = loop.request(JobRequest(seq=0, t=0.0, action="start", job_id="j", target_force_n=5.0, duration_s=20.0))
    assert reply.state == "approach", reply.reason
    loop.run(4000)
    final = loop.final_status()
    # the scaled reading is 5 N at a true 8 N: without the unscaled check the job would hold 8 N
    assert final is not None and final.state == "failed" and "hard limit" in final.reason, final
    assert max(loop.trace.fn_true_n) < settings.force_limit_n
