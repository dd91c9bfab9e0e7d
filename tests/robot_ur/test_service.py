"""``afrg robot-ur`` as a service: its configuration rules, and a silent F/T sensor in the middle of a
job leading the real controller (a separate process over Zenoh, real time, F/T feedback) to its safe
state. robot_ur runs in this process on its fake backend so the test holds the sensor's knobs."""

from __future__ import annotations

import importlib.util
import threading
import time

import pytest

from afrg_controller.grind import JobEvents, request_job
from afrg_robot_ur.config import RobotUrConfig
from afrg_robot_ur.model import ArmModel
from afrg_robot_ur.service import SERVICE_NAME, build_backend, run
from afrg_shared.cell import CellGeometry
from afrg_shared.config import ConfigError, ZenohSettings, load_config
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate, JobRequest, Wrench
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import Service
from afrg_shared.session import open_session

pytestmark = pytest.mark.timeout(120)

KEYS = CellKeys("cell0")
REALTIME = 'time.mode="realtime"'


def test_lock_step_is_refused_with_a_clear_error():
    with pytest.raises(ConfigError, match=r"time.mode = 'lockstep'.*realtime"):
        load_config(RobotUrConfig, overrides=['robot_ur.backend="fake"'], env={})
    cfg = load_config(RobotUrConfig, overrides=['robot_ur.backend="fake"', REALTIME], env={})
    assert cfg.time.mode == "realtime"


def test_the_rtde_backend_needs_the_robot_and_sensor_addresses():
    cfg = load_config(RobotUrConfig, overrides=[REALTIME], env={})
    with pytest.raises(ConfigError, match="robot_ur.arm.host is required"):
        build_backend(cfg)
    cfg = load_config(RobotUrConfig, overrides=[REALTIME, 'robot_ur.arm.host="192.0.2.10"'], env={})
    with pytest.raises(ConfigError, match="robot_ur.netft.host is required"):
        build_backend(cfg)
    with pytest.raises(ConfigError, match=r"rtde_frequency_hz = 5.0"):
        load_config(RobotUrConfig, overrides=[REALTIME, "robot_ur.arm.rtde_frequency_hz=5.0"], env={})


def test_without_ur_rtde_the_service_exits_with_an_install_hint(processes):
    if importlib.util.find_spec("rtde_control") is not None:
        pytest.skip("ur_rtde is installed here")
    proc = processes.start("robot_ur", afrg_argv("robot-ur", "--robot-host", "192.0.2.10", "--netft-host",
                                                 "192.0.2.11", "--set", REALTIME))
    assert wait_for(lambda: not proc.alive(), timeout_s=60.0)
    assert proc.popen.returncode == 1
    assert "pip install 'afrg-robot-ur[rtde]'" in proc.output()


class InProcessRobotUr:
    """``run()`` of the service on a thread, its fakes at hand."""

    def __init__(self, endpoint: str, *overrides: str) -> None:
        self.config = load_config(RobotUrConfig, overrides=[
            REALTIME, 'robot_ur.backend="fake"', f'zenoh.connect=["{endpoint}"]', *overrides], env={})
        self.backend = build_backend(self.config)
        self.fake = self.backend.fake
        self.svc = Service(SERVICE_NAME, self.config, handle_signals=False)
        self.svc.__enter__()
        self.exit_code = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.exit_code = run(self.config, self.svc, self.backend)

    def stats(self) -> dict:
        return self.svc.stats()

    def close(self) -> None:
        self.svc.stop()
        self.thread.join(timeout=10.0)
        self.svc.__exit__(None, None, None)


def test_a_silent_ft_sensor_makes_the_controller_retract_and_fail_the_job(endpoint, processes):
    # lenient watchdogs for a loaded 2-core machine (see LOADED_MACHINE_SET in test_full_job.py)
    controller = processes.start("controller", afrg_argv("controller", "--listen", endpoint, "--feedback", "ft",
                                                         "--set", REALTIME,
                                                         "--set", "controller.realtime_watchdog_periods=10"))
    robot = InProcessRobotUr(endpoint, "robot_ur.arm.stale_command_periods=10")
    session = open_session(ZenohSettings(connect=[endpoint]))
    events = JobEvents(session, KEYS)
    wrenches: list[tuple[float, float]] = []
    sub = session.declare_subscriber(KEYS.force_measured, lambda s: wrenches.append(
        (time.monotonic(), Wrench.decode(s.payload.to_bytes()).normal_force_n)))
    try:
        # no job id: the controller numbers its attempts, so a refusal while the stack starts up
        # (request_job asks again) is not mistaken for this job's end
        status = request_job(session, KEYS, JobRequest(seq=1, t=0.0, action="start", target_force_n=3.0,
                                                       duration_s=30.0), ready_timeout_s=60.0)
        assert status.state == "approach", (status.reason, controller.output()[-2000:])
        job_id = status.job_id
        assert wait_for(lambda: robot.fake.world.fn > 2.0, timeout_s=40.0), controller.output()[-2000:]
        time.sleep(1.0)  # grinding at the target
        robot.fake.server.silent = True
        final = events.wait_final(job_id, timeout_s=20.0)
        assert final is not None and final.state == "failed", (final, controller.output()[-2000:])
        assert "stale" in final.reason and "feedback" in final.reason, final.reason
        # the job failed because the wrenches stopped; while the sensor stays silent the driver,
        # still running (it asks the sensor to stream again), publishes none of its own making
        netft = robot.stats()["netft"]
        assert wait_for(lambda: robot.stats()["netft"]["restarts"] > netft["restarts"], timeout_s=20.0)
        assert robot.stats()["netft"]["published"] == netft["published"]
        assert wrenches, "the wrenches before the silence reached the network"
        # the tool left the work and went up to the safe height
        model = ArmModel(CellGeometry())
        top = CellGeometry().workpiece_top_z_m
        tcp = model.tcp(robot.fake.arm.read()[0])[0]
        assert robot.fake.world.penetration_m(tcp) == 0.0
        assert tcp[2] > top + 0.015, tcp
        assert robot.stats()["netft"]["restarts"] >= 1  # the driver kept asking the sensor to stream
        assert robot.exit_code is None and controller.alive()
    finally:
        sub.undeclare()
        events.close()
        session.close()
        robot.close()
    assert robot.exit_code == 0
    calls = robot.fake.control.names()
    assert calls[-2:] == ["speedStop", "stopScript"]  # shutdown stops the arm and the script


def test_the_rtde_backend_needs_no_sensor_address_without_netft():
    cfg = load_config(RobotUrConfig, overrides=[REALTIME, 'robot_ur.arm.host="192.0.2.10"',
                                                "robot_ur.netft.enabled=false"], env={})
    cfg.robot_ur.check_backend()  # no netft.host asked for

class FakeEstimates:
    """In place of the estimator: a ForceEstimate of the fake's contact force (at most ``cap_n``)
    every 10 ms, from a thread, until :meth:`close`."""

    def __init__(self, session, robot, cap_n: float = float("inf")) -> None:
        self._publisher = session.declare_publisher(KEYS.force_estimate)
        self._stop = threading.Event()
        self._robot, self._cap_n = robot, cap_n
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.01):
            seq += 1
            self._robot.fake.world.sensor_wrench(time.monotonic())  # updates the spring force, world.fn
            force = min(float(self._robot.fake.world.fn), self._cap_n)
            self._publisher.put(ForceEstimate(seq=seq, t=time.monotonic(), tick=max(self._robot.stats()["ticks"], 0),
                                              force_n=force, estimator="psdregnet", valid=True).encode())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._publisher.undeclare()



def test_without_netft_an_acoustic_job_runs_to_done_and_no_wrench_is_published(endpoint, processes):
    # robot_ur on its fakes with no F/T sensor configured, the real controller (its own process,
    # acoustic feedback) and, in place of the estimator, ForceEstimates of the fake's contact force
    controller = processes.start("controller", afrg_argv("controller", "--listen", endpoint, "--feedback", "acoustic",
                                                         "--set", REALTIME,
                                                         "--set", "controller.realtime_watchdog_periods=10"))
    robot = InProcessRobotUr(endpoint, "robot_ur.arm.stale_command_periods=10", "robot_ur.netft.enabled=false")
    session = open_session(ZenohSettings(connect=[endpoint]))
    events = JobEvents(session, KEYS)
    wrenches: list[Wrench] = []
    sub = session.declare_subscriber(KEYS.force_measured, lambda s: wrenches.append(Wrench.decode(s.payload.to_bytes())))
    feeder = FakeEstimates(session, robot)
    try:
        status = request_job(session, KEYS, JobRequest(seq=1, t=0.0, action="start", target_force_n=3.0,
                                                       duration_s=2.0), ready_timeout_s=60.0)
        assert status.state == "approach", (status.reason, controller.output()[-2000:])
        final = events.wait_final(status.job_id, timeout_s=60.0)
        assert final is not None and final.state == "done", (final, controller.output()[-2000:])
        assert final.metrics["evaluated_on_measured"] == 0.0  # nothing measured: on the feedback
        assert abs(final.metrics["mean_force_n"] - 3.0) < 0.3, final.metrics
        stats = robot.stats()
        assert stats["ticks"] > 100 and stats["netft"]["published"] == 0 and not stats["netft"]["tared"]
        assert "accepted" not in stats["netft"]  # no RDT client was started
        assert wrenches == []
        assert robot.exit_code is None and controller.alive()
    finally:
        feeder.close()
        sub.undeclare()
        events.close()
        session.close()
        robot.close()
    assert robot.exit_code == 0


def test_the_robots_own_tcp_force_is_published_and_trips_the_controller_whatever_the_audio_says(endpoint, processes):
    # no F/T sensor; the "audio" (ForceEstimates of the fake's contact force) stays plausible while
    # getActualTCPForce reports 20 N: the controller's last-resort limit (15 N) ends the job
    from afrg_shared.messages import ArmWrench

    controller = processes.start("controller", afrg_argv("controller", "--listen", endpoint, "--feedback", "acoustic",
                                                         "--set", REALTIME,
                                                         "--set", "controller.realtime_watchdog_periods=10",
                                                         "--set", "controller.arm_disagreement_n=0"))
    robot = InProcessRobotUr(endpoint, "robot_ur.arm.stale_command_periods=10", "robot_ur.netft.enabled=false")
    receive = robot.fake.receive
    session = open_session(ZenohSettings(connect=[endpoint]))
    events = JobEvents(session, KEYS)
    arm: list[ArmWrench] = []
    sub = session.declare_subscriber(KEYS.force_arm, lambda s: arm.append(ArmWrench.decode(s.payload.to_bytes())))
    feeder = FakeEstimates(session, robot, cap_n=3.0)
    try:
        # UR base frame = world turned by pi about z: the base x of the robot's answer is world -x
        receive.tcp_force = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
        assert wait_for(lambda: len(arm) > 5, 30.0, 0.02)
        assert arm[-1].source == "ur_rtde" and arm[-1].force_n.tolist() == [-0.5, 0.0, 0.0]
        assert arm[-1].normal_force_n == 0.0
        status = request_job(session, KEYS, JobRequest(seq=1, t=0.0, action="start", target_force_n=3.0,
                                                       duration_s=20.0), ready_timeout_s=60.0)
        assert status.state == "approach", (status.reason, controller.output()[-2000:])
        states: list[str] = []

        def on_event(event) -> None:
            states.append(event.state)
            if event.state == "grind":  # the surface normal is world (and base) +z
                receive.tcp_force = [0.5, 0.0, 20.0, 0.0, 0.0, 0.0]

        final = events.wait_final(status.job_id, timeout_s=60.0, on_event=on_event, accepted=True)
        assert final is not None and final.state == "failed", (final, controller.output()[-2000:])
        assert "grind" in states, states
        assert "arm's TCP force estimate 20.0 N" in final.reason and "arm_force_limit_n 15 N" in final.reason, \
            final.reason
        assert any(m.normal_force_n == 20.0 for m in arm)
    finally:
        feeder.close()
        sub.undeclare()
        events.close()
        session.close()
        robot.close()
    assert robot.exit_code == 0
