"""The RTDE side of robot_ur against the fakes of ur_rtde's control and receive interfaces: limits,
stops within one period (without blocking the loop), errors, shutdown, start-up, the period schedule,
the rate and robot model from the controller's dashboard. Manual clock: exact periods. The fakes behave
as ur_rtde 1.6.5 does (blocking speedStop, getStepTime 0 on a CB3, steady-clock waitPeriod without
catch-up, a watchdog that stops the control script); test_rtde_conformance.py checks their names and
arity against the real bindings."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from afrg_robot_ur.arm import (ArmControl, ArmDashboard, ArmError, ArmReceive, ControllerInfo, RtdeMissing,
                               UrArmDriver, check_controller, connect_rtde)
from afrg_robot_ur.config import ArmSettings
from afrg_robot_ur.fakes import (POLYSCOPE_VERSIONS, FakeArm, FakeDashboard, FakeRtdeControl, FakeRtdeReceive,
                                 ManualClock)
from afrg_shared.config import ConfigError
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


def _zero_speedjs(control, mark: int) -> list[str]:
    """The speedJ calls since ``mark`` that command zero speed (a stop ramp)."""
    return [name for name, args in control.calls[mark:] if name == "speedJ" and not any(args[0])]


def test_the_fakes_satisfy_the_interfaces_the_real_ur_rtde_objects_have():
    _, _, control, receive, _ = _rig()
    assert isinstance(control, ArmControl) and isinstance(receive, ArmReceive)
    assert isinstance(FakeDashboard(), ArmDashboard)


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
    while not driver.stopped:
        mark = len(control.calls)
        t = clock()
        driver.run_period()
        assert clock() - last_command_at < stale_after + 3 * PERIOD_S, "never stopped"
    stopped_at = t
    assert stopped_at - last_command_at > stale_after  # not while the command was still fresh
    assert stopped_at - last_command_at <= stale_after + PERIOD_S  # within one period of going stale
    assert _zero_speedjs(control, mark) == ["speedJ"]  # decelerating from this period on
    assert driver.stopped and "old" in driver.stop_reason and driver.counters.stale_stops == 1
    mark = len(control.calls)
    for _ in range(50):  # stays stopped (one speedStop once at rest), the fake arm comes to rest
        driver.run_period()
    assert control.count("speedStop") == 1 and driver.counters.stop_ramps == 1
    assert _zero_speedjs(control, mark) == [n for n in _calls_since(control, mark) if n == "speedJ"]
    assert np.abs(fake_arm.read()[1]).max() == 0.0


def test_a_safe_stop_command_stops_the_arm_in_the_next_period():
    _, _, control, _, driver = _rig()
    for _ in range(10):
        driver.submit(_cmd([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    driver.submit(_cmd([0.0, 0.3, 0.0, 0.0, 0.0, 0.0], safe_stop=True))
    mark = len(control.calls)
    step = driver.run_period()
    a = driver.settings.stop_deceleration_rad_s2
    speedjs = [c for c in control.calls[mark:] if c[0] == "speedJ"]
    assert speedjs == [("speedJ", ([0.0] * 6, a, PERIOD_S))]  # decelerating at once
    assert step.stopped and driver.counters.safe_stops == 1
    for _ in range(20):
        driver.run_period()
    assert ("speedStop", (a,)) in control.calls[mark:] and control.count("speedStop") == 1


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
    assert _calls_since(control, mark) == ["kickWatchdog", "speedStop", "stopScript"]  # kicked: speedStop blocks
    _, _, control, _, driver = _rig()
    control.fail("speedStop")
    mark = len(control.calls)
    driver.shutdown()
    assert _calls_since(control, mark) == ["kickWatchdog", "speedStop", "stopScript"]


def test_no_command_yet_means_the_arm_is_not_moved():
    _, _, control, _, driver = _rig()
    for _ in range(10):
        step = driver.run_period()
        assert step.state is not None and step.stopped
    assert control.count("speedJ") == 0 and control.count("speedStop") == 0


def test_a_missing_ur_rtde_package_gives_an_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails like an absent package
    with pytest.raises(RtdeMissing, match=r"pip install 'afrg-robot-ur\[rtde\]'"):
        connect_rtde(ArmSettings(host="192.0.2.1"))


# ------------------------------------------------------------------ stops that do not block the loop


def test_a_stale_stop_keeps_the_loop_running_and_the_robot_watchdog_kicked_while_the_arm_decelerates():
    # ur_rtde's speedStop blocks until the arm stands: from 1 rad/s at 10 rad/s² that is 0.1 s plus the
    # handshake, longer than the 10 Hz watchdog's 0.1 s; called from the loop it would starve the watchdog,
    # which stops the control script, and the next speedJ would be refused
    clock, fake_arm, control, _, driver = _rig(max_joint_speed_rad_s=1.0, max_joint_acceleration_rad_s2=40.0,
                                               stop_deceleration_rad_s2=10.0, robot_watchdog_min_hz=10.0)
    for _ in range(20):
        driver.submit(_cmd([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    assert fake_arm.read()[1][0] == pytest.approx(1.0)
    starts = []
    for _ in range(40):  # the controller is gone
        starts.append(clock())
        step = driver.run_period()
        assert step.state is not None
    assert step.stopped and "old" in driver.stop_reason
    gaps = np.diff(starts)
    assert fake_arm.watchdog_trips == 0 and fake_arm.running()
    assert control.count("speedStop") == 1 and driver.counters.stop_ramps == 1
    assert max(control.speed_stop_durations) < 0.1 / 4  # called at rest: the handshake only
    assert (gaps > PERIOD_S + 1e-9).sum() <= 1 and gaps.max() < 0.1 / 2  # a state every period but one
    assert np.abs(fake_arm.read()[1]).max() == 0.0
    driver.submit(_cmd([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))  # the controller is back: the script still runs
    step = driver.run_period()
    assert driver.fault is None and not step.stopped


def test_the_fake_speed_stop_blocks_for_the_deceleration_and_a_starved_watchdog_stops_the_script():
    clock, fake_arm, control, _, driver = _rig(max_joint_speed_rad_s=1.0, max_joint_acceleration_rad_s2=40.0,
                                               robot_watchdog_min_hz=10.0)
    for _ in range(20):
        driver.submit(_cmd([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        driver.run_period()
    t0 = clock()
    assert control.speedStop(10.0) is False  # 0.1 s + handshake without a kick: the script is stopped
    assert clock() - t0 == pytest.approx(0.1 + 2 * PERIOD_S)
    assert fake_arm.watchdog_trips == 1
    assert control.speedJ([0.1] + [0.0] * 5, 1.0, PERIOD_S) is False


# ------------------------------------------------------------------ the period schedule


def _stalling(receive, clock, stalls: dict[int, float]):
    """Make the ``i``-th getActualQ call take ``stalls[i]`` seconds of the manual clock."""
    real = receive.getActualQ
    calls = iter(range(10**6))

    def getActualQ():  # noqa: N802 (ur_rtde's name)
        clock.advance(stalls.get(next(calls), 0.0))
        return real()

    receive.getActualQ = getActualQ


def test_an_overrun_is_caught_up_by_the_next_period_and_a_long_stall_resynchronises():
    # ur_rtde's waitPeriod(t) sleeps until t + period and never catches up by itself: the driver passes
    # its schedule's start, not the time the period began
    clock, _, control, receive, driver = _rig()
    _stalling(receive, clock, {3: 1.5 * PERIOD_S, 12: 3.2 * PERIOD_S})  # period 3 takes 1.5 periods
    t0 = clock()
    ends = []
    for _ in range(20):
        driver.run_period()
        ends.append(clock() - t0)
    np.testing.assert_allclose(ends[:3], PERIOD_S * np.arange(1, 4), atol=1e-9)
    np.testing.assert_allclose(ends[4:12], PERIOD_S * np.arange(5, 13), atol=1e-9)  # back on the schedule
    assert driver.counters.overruns == 2
    assert driver.counters.missed_periods == 2  # 3.2 periods late: two whole periods skipped
    np.testing.assert_allclose(np.diff(ends[13:]), PERIOD_S, atol=1e-9)  # a fresh schedule from the stall
    assert all(isinstance(args[0], type(control.initPeriod())) for name, args in control.calls if name == "waitPeriod")


# ------------------------------------------------------------------ rate and robot model from the controller


def _rtde_modules(generation: str, model: str = "UR5", created: list | None = None, dashboard=None):
    created = created if created is not None else []

    class _Control:
        @staticmethod
        def RTDEControlInterface(host, frequency):  # noqa: N802 (ur_rtde's name)
            created.append(("control", host, frequency))
            return FakeRtdeControl(FakeArm(), frequency, generation=generation)

    class _Receive:
        @staticmethod
        def RTDEReceiveInterface(host, frequency):  # noqa: N802
            created.append(("receive", host, frequency))
            return FakeRtdeReceive(FakeArm())

    class _Dashboard:
        @staticmethod
        def DashboardClient(host):  # noqa: N802
            created.append(("dashboard", host))
            return dashboard or FakeDashboard(POLYSCOPE_VERSIONS[generation], model)

    return _Control, _Receive, _Dashboard


def test_the_rate_comes_from_the_controller_version_not_from_get_step_time_which_is_zero_on_a_cb3():
    assert FakeRtdeControl(FakeArm(), 125.0, generation="cb3").getStepTime() == 0.0  # as ur_rtde on a CB3
    created: list = []
    conn = connect_rtde(ArmSettings(host="ur5.local"), modules=_rtde_modules("cb3", created=created))
    assert conn.frequency_hz == 125.0 and conn.controller.generation == "cb3"
    assert created == [("dashboard", "ur5.local"), ("control", "ur5.local", 125.0), ("receive", "ur5.local", 125.0)]
    conn = connect_rtde(ArmSettings(host="ur5e.local", robot_model="ur5e"), modules=_rtde_modules("e-series", "UR5e"))
    assert conn.frequency_hz == 500.0
    conn = connect_rtde(ArmSettings(host="ur5e.local", robot_model="ur5e", rtde_frequency_hz=125.0),
                        modules=_rtde_modules("e-series"))
    assert conn.frequency_hz == 125.0  # configured, below the native rate


def test_a_cb3_at_500_hz_is_refused():
    with pytest.raises(ConfigError, match=r"rtde_frequency_hz = 500.0.*cb3.*125 Hz at most"):
        ArmSettings(host="ur5.local", robot_model="ur5", rtde_frequency_hz=500.0)
    with pytest.raises(ArmError, match=r"rtde_frequency_hz = 250: a cb3 controller .* 125 Hz at most"):
        check_controller(_unchecked(ArmSettings(), rtde_frequency_hz=250.0), ControllerInfo("3.15.7.106331", "UR5"))


def _unchecked(settings: ArmSettings, **fields) -> ArmSettings:
    """``settings`` with ``fields`` set past ``__post_init__`` (what a controller check must catch anyway)."""
    out = dataclasses.replace(settings)
    for name, value in fields.items():
        object.__setattr__(out, name, value)
    return out


@pytest.mark.parametrize("configured, version, model", [("ur5", POLYSCOPE_VERSIONS["e-series"], "UR5"),
                                                         ("ur5e", POLYSCOPE_VERSIONS["cb3"], "UR5"),
                                                         ("ur5", POLYSCOPE_VERSIONS["cb3"], "UR10")])
def test_a_robot_model_other_than_the_configured_one_refuses_to_start(configured, version, model):
    generation = "cb3" if version.startswith("3.") else "e-series"
    created: list = []
    with pytest.raises(ArmError, match=rf"robot_model = {configured!r}.*reports a {model!r}.*refusing to start"):
        connect_rtde(ArmSettings(host="arm", robot_model=configured),
                     modules=_rtde_modules(generation, model, created, FakeDashboard(version, model)))
    assert [c[0] for c in created] == ["dashboard"]  # no RTDE interface was opened: nothing can move


def test_an_unreachable_dashboard_server_is_a_clear_error():
    dashboard = FakeDashboard()
    dashboard.fail("connect", RuntimeError("Connection refused"))
    with pytest.raises(ArmError, match=r"dashboard server at arm:29999 \(Connection refused\)"):
        connect_rtde(ArmSettings(host="arm"), modules=_rtde_modules("cb3", dashboard=dashboard))
    with pytest.raises(ArmError, match="neither a CB3"):
        ControllerInfo("1.8.0", "UR5").generation  # noqa: B018


@pytest.mark.parametrize("bad", [[1.0, 2.0], ["a"] * 6, [float("nan")] * 6, [[1.0, 2.0], [3.0]]])
def test_a_malformed_tcp_force_is_counted_and_left_out_without_stopping_the_arm(bad):
    _, _, control, receive, driver = _rig(publish_tcp_force=True)
    receive.tcp_force = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0]
    driver.submit(_cmd([0.01] * 6))
    step = driver.run_period()
    assert step.state.tcp_force is not None and step.state.tcp_force[2] == 4.0
    receive.tcp_force = bad
    driver.submit(_cmd([0.01] * 6))
    step = driver.run_period()
    assert step.state is not None and step.state.tcp_force is None and not step.stopped
    assert driver.counters.invalid_tcp_force == 1 and control.count("speedStop") == 0
