"""The RTDE side of robot_ur against the fakes of ur_rtde's control and receive interfaces: limits,
stops within one period, errors, shutdown, start-up, rate detection. Manual clock: exact periods."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from afrg_robot_ur.arm import ArmControl, ArmError, ArmReceive, RtdeMissing, UrArmDriver, connect_rtde, detect_rate_hz
from afrg_robot_ur.config import ArmSettings
from afrg_robot_ur.fakes import FakeArm, FakeRtdeControl, FakeRtdeReceive, ManualClock
from afrg_shared.cell import HOME_Q_RAD, CellGeometry, tcp_in_flange
from afrg_shared.messages import JointCommand

RATE_HZ = 125.0
PERIOD_S = 1.0 / RATE_HZ
CONTROL_PERIOD_S = 0.01  # the controller at 100 Hz


def _rig(**arm):
    settings = dataclasses.replace(ArmSettings(), **arm)
    clock = ManualClock()
    fake_arm = FakeArm(HOME_Q_RAD, clock)
    control = FakeRtdeControl(fake_arm, RATE_HZ, sleep_until=clock.sleep_until)
    receive = FakeRtdeReceive(fake_arm)
    driver = UrArmDriver(control, receive, settings, frequency_hz=RATE_HZ, command_period_s=CONTROL_PERIOD_S,
                         tcp_in_flange_m=tcp_in_flange(CellGeometry()), clock=clock)
    driver.start()
    return clock, fake_arm, control, receive, driver


def _cmd(dq, safe_stop=False) -> JointCommand:
    return JointCommand(seq=1, t=0.0, tick=0, dq_rad_s=np.array(dq, dtype=float), safe_stop=safe_stop)


def _speedj_args(control) -> list[list[float]]:
    return [args[0] for name, args in control.calls if name == "speedJ"]


def _calls_since(control, mark: int) -> list[str]:
    return [name for name, _ in control.calls[mark:]]


def test_the_fakes_satisfy_the_interfaces_the_real_ur_rtde_objects_have():
    _, _, control, receive, _ = _rig()
    assert isinstance(control, ArmControl) and isinstance(receive, ArmReceive)


def test_start_sends_the_tcp_of_the_cell_geometry_the_payload_and_the_robot_watchdog():
    _, _, control, _, driver = _rig(payload_mass_kg=1.7, payload_cog_m=(0.0, 0.01, 0.07), robot_watchdog_min_hz=20.0)
    assert control.tcp == pytest.approx([0.0125, 0.0, 0.12, 0.0, 0.0, 0.0])  # disc rim, flange orientation
    assert control.payload == (1.7, [0.0, 0.01, 0.07])
    assert ("setWatchdog", (20.0,)) in control.calls
    for _ in range(5):
        driver.run_period()
    assert control.count("kickWatchdog") == 5  # kicked every period


def test_start_fails_clearly_when_the_robot_refuses_the_tcp():
    clock = ManualClock()
    fake_arm = FakeArm(HOME_Q_RAD, clock)
    control = FakeRtdeControl(fake_arm, RATE_HZ, sleep_until=clock.sleep_until)
    control.refuse("setTcp")
    driver = UrArmDriver(control, FakeRtdeReceive(fake_arm), ArmSettings(), frequency_hz=RATE_HZ,
                         command_period_s=CONTROL_PERIOD_S, tcp_in_flange_m=(0.0, 0.0, 0.1), clock=clock)
    with pytest.raises(ArmError, match="setTcp"):
        driver.start()


def test_a_speed_above_the_limit_is_scaled_down_keeping_its_direction():
    _, _, control, _, driver = _rig(max_joint_speed_rad_s=1.0, max_joint_acceleration_rad_s2=40.0)
    for _ in range(20):
        driver.submit(_cmd([2.0, -1.0, 0.0, 0.5, 0.0, 0.0]))
        driver.run_period()
    sent = np.array(_speedj_args(control))
    assert np.abs(sent).max() <= 1.0 + 1e-12
    np.testing.assert_allclose(sent[-1], [1.0, -0.5, 0.0, 0.25, 0.0, 0.0])  # direction kept
    assert driver.counters.clamped == 20


def test_the_change_of_commanded_speed_per_period_is_limited_by_the_joint_acceleration():
    accel = 8.0
    _, fake_arm, control, _, driver = _rig(max_joint_acceleration_rad_s2=accel)
    step = accel * PERIOD_S  # 0.064 rad/s per period
    for _ in range(12):
        driver.submit(_cmd([0.5, 0.0, -0.25, 0.0, 0.0, 0.0]))
        driver.run_period()
    sent = np.array(_speedj_args(control))
    deltas = np.abs(np.diff(np.vstack([np.zeros(6), sent]), axis=0)).max(axis=1)
    assert deltas.max() <= step + 1e-12
    np.testing.assert_allclose(sent[0], [step, 0.0, -step / 2, 0.0, 0.0, 0.0])  # ramped along the command
    np.testing.assert_allclose(sent[-1], [0.5, 0.0, -0.25, 0.0, 0.0, 0.0])  # reached in 8 periods
    assert driver.counters.rate_limited == 7
    assert all(args[1] == accel and args[2] == pytest.approx(PERIOD_S)
               for name, args in control.calls if name == "speedJ")
    # a reversal is limited as well
    mark = len(control.calls)
    driver.submit(_cmd([-0.5, 0.0, 0.25, 0.0, 0.0, 0.0]))
    driver.run_period()
    reversed_first = [args[0] for name, args in control.calls[mark:] if name == "speedJ"][0]
    assert reversed_first[0] == pytest.approx(0.5 - step)
    assert fake_arm.read()[1][0] > 0.3  # the fake arm followed the ramp


def test_a_stale_command_stops_the_arm_within_one_period():
    clock, fake_arm, control, _, driver = _rig(stale_command_periods=3)
    for _ in range(10):  # moving under fresh commands
        last_command_at = clock()
        driver.submit(_cmd([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    assert control.count("speedStop") == 0 and not driver.stopped
    stale_after = 3 * CONTROL_PERIOD_S
    while control.count("speedStop") == 0:
        mark = len(control.calls)
        t = clock()
        driver.run_period()
        assert clock() - last_command_at < stale_after + 3 * PERIOD_S, "never stopped"
    stopped_at = t
    assert stopped_at - last_command_at > stale_after  # not while the command was still fresh
    assert stopped_at - last_command_at <= stale_after + PERIOD_S  # within one period of going stale
    assert "speedJ" not in _calls_since(control, mark)
    assert driver.stopped and "old" in driver.stop_reason and driver.counters.stale_stops == 1
    mark = len(control.calls)
    for _ in range(50):  # stays stopped (one speedStop), the fake arm comes to rest
        driver.run_period()
    assert "speedJ" not in _calls_since(control, mark) and control.count("speedStop") == 1
    assert np.abs(fake_arm.read()[1]).max() == 0.0


def test_a_safe_stop_command_stops_the_arm_in_the_next_period():
    _, _, control, _, driver = _rig()
    for _ in range(10):
        driver.submit(_cmd([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    driver.submit(_cmd([0.0, 0.3, 0.0, 0.0, 0.0, 0.0], safe_stop=True))
    mark = len(control.calls)
    step = driver.run_period()
    calls = _calls_since(control, mark)
    assert "speedStop" in calls and "speedJ" not in calls
    assert step.stopped and driver.counters.safe_stops == 1
    assert ("speedStop", (driver.settings.stop_deceleration_rad_s2,)) in control.calls[mark:]


def test_after_a_stop_the_arm_resumes_from_its_measured_speed_not_from_zero():
    accel = 8.0
    _, fake_arm, control, _, driver = _rig(max_joint_acceleration_rad_s2=accel, stop_deceleration_rad_s2=2.0)
    for _ in range(20):
        driver.submit(_cmd([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    driver.submit(_cmd([0.5, 0.0, 0.0, 0.0, 0.0, 0.0], safe_stop=True))
    driver.run_period()
    driver.run_period()  # decelerating at 2 rad/s²: still moving
    measured = fake_arm.read()[1][0]
    assert 0.3 < measured < 0.5
    mark = len(control.calls)
    driver.submit(_cmd([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
    driver.run_period()
    first = [args[0] for name, args in control.calls[mark:] if name == "speedJ"][0]
    assert abs(first[0] - measured) <= accel * PERIOD_S + 1e-9


@pytest.mark.parametrize("method", ["speedJ", "getActualQ", "getActualQd", "kickWatchdog", "isConnected"])
def test_an_exception_from_the_interface_stops_the_arm_and_is_reported(method):
    _, _, control, receive, driver = _rig()
    for _ in range(5):
        driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    target = receive if method in ("getActualQ", "getActualQd", "isConnected") else control
    target.fail(method, RuntimeError("RTDE: connection reset by peer"))
    driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
    mark = len(control.calls)
    step = driver.run_period()
    assert "speedStop" in _calls_since(control, mark)
    assert step.state is None and step.stopped
    assert driver.fault is not None and "connection reset by peer" in driver.fault
    assert driver.counters.interface_errors == 1
    mark = len(control.calls)
    for _ in range(5):  # latched: nothing moves the arm again
        driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    assert "speedJ" not in _calls_since(control, mark)


def test_a_refused_speedj_a_lost_connection_and_an_invalid_state_stop_the_arm():
    for breaker, words in ((lambda c, r: c.refuse("speedJ"), "refused speedJ"),
                           (lambda c, r: r.disconnect(), "connection"),
                           (lambda c, r: setattr(r, "q_override", [float("nan")] * 6), "invalid joint state")):
        _, _, control, receive, driver = _rig()
        driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
        breaker(control, receive)
        mark = len(control.calls)
        driver.run_period()
        assert "speedStop" in _calls_since(control, mark), words
        assert words in driver.fault


def test_a_failing_speed_stop_is_counted_and_does_not_raise():
    _, _, control, _, driver = _rig()
    driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
    driver.run_period()
    control.fail("speedJ")
    control.fail("speedStop")
    step = driver.run_period()  # must not raise
    assert step.stopped and driver.counters.speed_stop_errors == 1


def test_shutdown_stops_the_arm_then_ends_the_rtde_script_even_if_the_stop_fails():
    _, _, control, _, driver = _rig()
    driver.submit(_cmd([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
    driver.run_period()
    mark = len(control.calls)
    driver.shutdown()
    assert _calls_since(control, mark) == ["speedStop", "stopScript"]
    _, _, control, _, driver = _rig()
    control.fail("speedStop")
    mark = len(control.calls)
    driver.shutdown()
    assert _calls_since(control, mark) == ["speedStop", "stopScript"]


def test_no_command_yet_means_the_arm_is_not_moved():
    _, _, control, _, driver = _rig()
    for _ in range(10):
        step = driver.run_period()
        assert step.state is not None and step.stopped
    assert control.count("speedJ") == 0 and control.count("speedStop") == 0


def test_the_rate_is_detected_from_the_robot_step_time():
    assert detect_rate_hz(0.008) == 125.0  # CB3
    assert detect_rate_hz(0.002) == 500.0  # e-Series
    with pytest.raises(ArmError, match="rtde_frequency_hz"):
        detect_rate_hz(0.0)

    created = []

    class _Module:
        def __init__(self, step_s):
            self.step_s = step_s

        def RTDEControlInterface(self, host, frequency):  # noqa: N802 (ur_rtde's name)
            created.append(("control", host, frequency))
            control = FakeRtdeControl(FakeArm(), 1.0 / self.step_s)
            return control

        def RTDEReceiveInterface(self, host, frequency):  # noqa: N802
            created.append(("receive", host, frequency))
            return FakeRtdeReceive(FakeArm())

    conn = connect_rtde(ArmSettings(host="ur5e.local"), modules=(_Module(0.002), _Module(0.002)))
    assert conn.frequency_hz == 500.0
    assert created == [("control", "ur5e.local", -1.0), ("receive", "ur5e.local", -1.0)]  # ur_rtde's "native"
    conn = connect_rtde(ArmSettings(host="ur5", rtde_frequency_hz=125.0), modules=(_Module(0.002), _Module(0.002)))
    assert conn.frequency_hz == 125.0  # configured wins


def test_a_missing_ur_rtde_package_gives_an_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails like an absent package
    with pytest.raises(RtdeMissing, match=r"pip install 'afrg-robot-ur\[rtde\]'"):
        connect_rtde(ArmSettings(host="192.0.2.1"))
