"""The arm's TCP wrench estimate (joint torques through the Jacobian, with a current-based
estimate's bias and noise) and the fault schedule of robot_sim (docs/robot_sim.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afrg_robot_sim.arm_wrench import ArmWrenchSettings
from afrg_robot_sim.cell import Scenario, SimulatedCell
from afrg_robot_sim.drive import FixedPointDriver
from afrg_robot_sim.faults import FaultSettings
from afrg_shared.config import ConfigError

EXACT = ArmWrenchSettings(joint_torque_noise_nm=[0.0] * 6, joint_torque_bias_nm=[0.0] * 6,
                          joint_friction_error_nm=[0.0] * 6)


def _run(scenario: Scenario, ticks: int = 400, target_n: float = 3.0):
    cell = SimulatedCell(scenario, 100.0)
    obs = cell.reset()
    driver = FixedPointDriver(cell, target_force_n=target_n)
    out = []
    for _ in range(ticks):
        obs = cell.step(driver.command(obs))
        out.append(obs)
    return cell, out


def test_without_errors_the_arms_estimate_is_the_contact_force_through_the_jacobian():
    _, obs = _run(Scenario(seed=1, arm_wrench=EXACT))
    steady = [o for o in obs[-50:]]
    assert all(o.truth.in_contact for o in steady)
    for o in steady:
        assert o.arm_wrench.normal_force_n == pytest.approx(o.truth.fn_true_n, abs=0.05)
        assert o.arm_wrench.source == "robot_sim"
    assert obs[0].arm_wrench.normal_force_n == pytest.approx(0.0, abs=1e-9)  # in the air


def test_the_default_estimate_is_biased_by_newtons_and_noisy_and_changes_no_other_stream():
    biases, errors = [], []
    for seed in range(4):
        _, obs = _run(Scenario(seed=seed))
        air = np.array([o.arm_wrench.normal_force_n for o in obs[:20]])
        tared = np.array([o.arm_wrench.normal_force_n - air.mean() - o.truth.fn_true_n for o in obs[-150:]])
        biases.append(abs(air.mean()))
        errors.append(tared.std())
    assert max(biases) > 1.0  # several newtons untared on some arms
    assert 0.1 < float(np.mean(errors)) < 1.0
    _, plain = _run(Scenario(seed=2, arm_wrench=ArmWrenchSettings(enabled=False)), ticks=250)
    _, with_arm = _run(Scenario(seed=2), ticks=250)
    assert plain[-1].arm_wrench is None and with_arm[-1].arm_wrench is not None
    for a, b in zip(plain, with_arm):
        assert np.array_equal(a.audio.samples, b.audio.samples) and a.truth.fn_true_n == b.truth.fn_true_n


def test_each_fault_starts_after_its_contact_onset_and_ends():
    onset_s = None
    for kind in ("mic_unplugged", "clipping", "stall", "clock_jump"):
        cell, obs = _run(Scenario(seed=0, faults=FaultSettings(kinds=[kind], after_contact_s=0.5, duration_s=0.5)),
                         ticks=450)
        first_contact = next(o.tick for o in obs if o.truth.in_contact)
        onset_s = first_contact / 100.0
        hit = [o for o in obs if onset_s + 0.52 < o.t <= onset_s + 0.98]  # (a tick off at the ends)
        after = obs[-1]
        if kind == "mic_unplugged":
            assert all(not o.audio.samples.any() for o in hit) and after.audio.samples.any()
        elif kind == "clipping":
            assert all(np.abs(o.audio.samples).max() == 1.0 for o in hit)
            assert np.abs(after.audio.samples).max() < 0.9
        elif kind == "stall":
            free = 577.8 * 2 * math.pi
            assert min(o.truth.tool_speed_rad_s for o in hit) < 0.45 * free
            assert after.truth.tool_speed_rad_s > 0.7 * free  # the brake is off again
        else:
            assert after.audio.start_sample == (after.tick - 1) * 960 + 4800  # skipped 50 ms, for good
        assert cell.faults.onsets == 1


def test_an_unknown_fault_is_refused_naming_it():
    with pytest.raises(ConfigError, match="faults.kinds entry 'unplug'"):
        FaultSettings(kinds=["unplug"])
    with pytest.raises(ConfigError, match="arm_wrench.joint_torque_noise_nm must have 6 entries"):
        ArmWrenchSettings(joint_torque_noise_nm=[0.1])
