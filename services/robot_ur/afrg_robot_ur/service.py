"""``afrg robot-ur``: a real UR arm and an ATI NetFT/Axia F/T sensor in place of robot_sim.

Same keys, messages and job API as robot_sim in real-time mode (docs/architecture.md):

* ``robot/state``: one :class:`RobotState` per arm period (125 Hz CB3, 500 Hz e-Series), tick
  ``i`` = the ``i``-th period since start, ``t`` = monotonic wall time, TCP pose by the
  configured arm's kinematics (:mod:`afrg_robot_ur.model`; the CB3 UR5's by default);
* ``robot/command``: the latest :class:`JointCommand` is applied with ``speedJ`` every period
  (zero-order hold), clamped and rate limited; stale or ``safe_stop`` commands stop the arm
  (:class:`afrg_robot_ur.arm.UrArmDriver`);
* ``force/measured``: one :class:`Wrench` per ``netft.publish_rate_hz`` period, the mean of the
  sensor's records since the previous one, bias and tool weight removed, tick = the latest arm
  tick. A silent sensor publishes nothing, so the controller's watchdog sees the gap;
* ``force/arm``: one :class:`ArmWrench` per arm period with the state (``arm.publish_tcp_force``):
  the controller's own TCP wrench estimate (``getActualTCPForce``) turned into the world frame.

There is no lock-step: a real arm does not wait. ``robot_ur.backend = "fake"`` runs the
fakes of :mod:`afrg_robot_ur.fakes` in-process (kinematic arm, spring contact, NetFT server on
loopback) for demos and tests. The F/T stream runs on its own thread; the arm loop owns the
main thread.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from afrg_shared.cell import SURFACE_NORMAL, tcp_in_flange
from afrg_shared.config import ConfigError
from afrg_shared.messages import ArmWrench, JointCommand, RobotState
from afrg_shared.runtime import Service, configure_logging

from .arm import (ArmControl, ArmError, ArmReceive, ControllerInfo, RtdeMissing, UrArmDriver, check_controller,
                  connect_rtde, read_controller_info)
from .config import RobotUrConfig
from .model import UR_BASE_IN_WORLD, ArmModel
from .netft import NetFtClient, ToolGravity, rpy_matrix, tare, wrench_message

SERVICE_NAME = "robot_ur"
SWITCH_INTERVAL_S = 0.0005
log = logging.getLogger("afrg.robot_ur")


@dataclass
class Backend:
    """The hardware (or its fakes) one runner drives."""

    control: ArmControl
    receive: ArmReceive
    frequency_hz: float
    netft_address: tuple[str, int] | None  # None: no F/T sensor
    controller: ControllerInfo | None = None  # what the controller's dashboard reported
    close: Callable[[], None] = field(default=lambda: None)
    fake: object = None  # the FakeCell of backend = "fake"


def build_backend(config: RobotUrConfig) -> Backend:
    """Connect the configured backend; raises ConfigError, ArmError or RtdeMissing."""
    rs = config.robot_ur
    rs.check_backend()
    nf = rs.netft
    if rs.backend == "fake":
        from .fakes import build_fake_cell

        cell = build_fake_cell(rs)
        info = read_controller_info(cell.dashboard, "fake")
        check_controller(rs.arm, info)  # the same model and rate checks as on the real arm
        address = ("127.0.0.1", cell.server.port) if nf.enabled else None
        return Backend(cell.control, cell.receive, cell.control.frequency_hz, address, info, cell.close, cell)
    conn = connect_rtde(rs.arm)
    return Backend(conn.control, conn.receive, conn.frequency_hz, (nf.host, nf.port) if nf.enabled else None,
                   conn.controller)


class RobotUrRunner:
    """The adapter: one :class:`UrArmDriver` and one F/T stream behind a :class:`Service`."""

    def __init__(self, config: RobotUrConfig, svc: Service, backend: Backend) -> None:
        self.config = config
        self.svc = svc
        self.backend = backend
        rs = config.robot_ur
        self.model = ArmModel(rs.geometry, rs.arm.kinematics())  # the F/T thread only reads rotations
        self.driver = UrArmDriver(backend.control, backend.receive, rs.arm, frequency_hz=backend.frequency_hz,
                                  command_period_s=1.0 / config.time.control_rate_hz,
                                  tcp_in_flange_m=tcp_in_flange(rs.geometry))
        nf = rs.netft
        self.r_flange_sensor = rpy_matrix(nf.sensor_rpy_in_flange_rad)
        self.sensor_in_flange_m = np.asarray(nf.sensor_offset_in_flange_m, dtype=float)
        self.gravity = ToolGravity(nf.tool_mass_kg, nf.tool_com_m, self.r_flange_sensor, nf.gravity_m_s2)
        self.client: NetFtClient | None = None
        self.tick = -1
        self.wrench_seq = 0
        self.wrenches = 0
        self.silent_periods = 0
        self.ft_errors = 0
        self._rotation = np.eye(3)  # world <- flange of the latest state
        self._rotation_lock = threading.Lock()
        keys = svc.keys
        self._state_pub = svc.loop_publisher(keys.robot_state)
        self._wrench_pub = svc.loop_publisher(keys.force_measured)
        self._arm_pub = svc.loop_publisher(keys.force_arm) if rs.arm.publish_tcp_force else None
        svc.subscribe(keys.robot_command, JointCommand, self.driver.submit)
        svc.add_stats("ticks", lambda: self.tick)
        svc.add_stats("rate_hz", lambda: self.driver.frequency_hz)
        svc.add_stats("backend", lambda: rs.backend)
        svc.add_stats("mode", lambda: config.time.mode)
        svc.add_stats("arm", self._arm_stats)
        svc.add_stats("netft", self._netft_stats)

    # ------------------------------------------------------------------ stats

    def _arm_stats(self) -> dict:
        d = self.driver
        return {**asdict(d.counters), "stopped": d.stopped, "stop_reason": d.stop_reason,
                "fault": d.fault or "", "safety_mode": -1 if d.safety_mode is None else int(d.safety_mode),
                "late_periods": d.counters.overruns}

    def _netft_stats(self) -> dict:
        base = self.client.stats() if self.client is not None else {}
        return {**base, "published": self.wrenches, "silent_periods": self.silent_periods,
                "errors": self.ft_errors, "bias": self.gravity.bias.tolist(), "tared": self.gravity.tared}

    # ------------------------------------------------------------------ start

    def start(self) -> None:
        """TCP and payload to the robot; model check; F/T streaming and tare; then the robot's
        watchdog, last: it stops the control script unless kicked within ``1 / min_hz`` (the tare
        alone takes longer)."""
        self.driver.start(watchdog=False)
        self._start_sensor()
        self.driver.start_watchdog()

    def _start_sensor(self) -> None:
        q = np.asarray(self.backend.receive.getActualQ(), dtype=float)
        _, rot = self.model.tcp(q)
        self._set_rotation(rot)
        tol = self.config.robot_ur.arm.tcp_check_tolerance_m
        if tol > 0:
            try:
                mismatch = self.model.tcp_mismatch_m(q, self.backend.receive.getActualTCPPose())
            except Exception as exc:  # informative only
                log.warning("could not read the robot's TCP pose for the model check: %r", exc)
            else:
                if mismatch > tol:
                    log.warning("the robot's TCP is %.1f mm from the URDF model's at the same joint angles "
                                "(tolerance %.1f mm): check robot_ur.geometry (tool_length_m, disc_radius_m), "
                                "robot_ur.arm.robot_model (%s) and its dh_* values", mismatch * 1e3, tol * 1e3,
                                self.config.robot_ur.arm.robot_model)
        nf = self.config.robot_ur.netft
        if self.backend.netft_address is None:
            log.info("F/T sensor disabled: no force/measured")
            return
        host, port = self.backend.netft_address
        self.client = NetFtClient(host, port, counts_per_force=nf.counts_per_force,
                                  counts_per_torque=nf.counts_per_torque,
                                  reject_status_errors=nf.reject_status_errors,
                                  restart_after_silence_s=nf.restart_after_silence_s,
                                  socket_timeout_s=nf.socket_timeout_s)
        self.client.start()
        if nf.tare_at_start and nf.tare != "none":
            try:
                bias = tare(self.client, self.gravity, nf.tare, rot, samples=nf.tare_samples,
                            timeout_s=nf.tare_timeout_s)
            except TimeoutError as exc:
                raise ArmError(f"F/T tare failed: {exc} (is the sensor at {host}:{port} powered and "
                               "reachable, RDT enabled?)") from None
            log.info("F/T tare (%s): bias %s N, N·m", nf.tare, np.round(bias, 4).tolist())

    def _set_rotation(self, rot: np.ndarray) -> None:
        with self._rotation_lock:
            self._rotation = rot

    def rotation(self) -> np.ndarray:
        with self._rotation_lock:
            return self._rotation

    # ------------------------------------------------------------------ the arm loop (main thread)

    def run_arm(self, max_run_s: float = 0.0) -> None:
        stop = self.svc.stop_event
        t_end = time.monotonic() + max_run_s if max_run_s > 0 else math.inf
        while not stop.is_set() and time.monotonic() < t_end:
            step = self.driver.run_period()
            if step.state is not None:
                self._publish_state(step.state.q_rad, step.state.dq_rad_s, step.state.t_s)
                if step.state.tcp_force is not None and self._arm_pub is not None:
                    self._publish_tcp_force(step.state.tcp_force, step.state.t_s)
            if self.driver.fault is not None:
                return

    def _publish_state(self, q: np.ndarray, dq: np.ndarray, t_s: float) -> None:
        pos, rot = self.model.tcp(q)
        self._set_rotation(rot)
        self.tick += 1
        self._state_pub.put(RobotState(seq=self.tick, t=max(t_s, 0.0), tick=self.tick, q_rad=q,
                                       dq_rad_s=np.clip(dq, -10.0, 10.0), tcp_pos_m=pos,
                                       tcp_quat_wxyz=ArmModel.quat_wxyz(rot)))

    def _publish_tcp_force(self, wrench_base: np.ndarray, t_s: float) -> None:
        """The robot's TCP wrench estimate (UR base frame) as an ArmWrench in the world frame."""
        sign = self.config.robot_ur.arm.tcp_force_sign
        force = sign * (UR_BASE_IN_WORLD @ wrench_base[:3])
        torque = sign * (UR_BASE_IN_WORLD @ wrench_base[3:])
        self._arm_pub.put(ArmWrench(seq=self.tick, t=max(t_s, 0.0), tick=self.tick, force_n=force, torque_nm=torque,
                                    normal_force_n=float(np.asarray(SURFACE_NORMAL, dtype=float) @ force),
                                    source="ur_rtde"))

    # ------------------------------------------------------------------ the F/T loop (own thread)

    def run_ft(self) -> None:
        client = self.client
        if client is None:
            return
        rate = self.config.robot_ur.netft.publish_rate_hz or self.config.time.control_rate_hz
        period = 1.0 / rate
        stop = self.svc.stop_event
        next_t = time.monotonic() + period
        client.take()  # what came in during start-up is old
        while not stop.is_set():
            try:
                client.poll(next_t)
                mean, n = client.take()
                if n:
                    self._publish_wrench(mean)
                else:
                    self.silent_periods += 1
            except Exception as exc:  # a broken datagram path must not end the stream for good
                self.ft_errors += 1
                self.svc.burst_log.warning("ft", f"F/T stream error: {exc!r}")
                stop.wait(period)
            next_t += period
            now = time.monotonic()
            if now > next_t + period:
                next_t = now + period  # descheduled: resynchronise instead of bursting

    def _publish_wrench(self, mean_raw: np.ndarray) -> None:
        rot = self.rotation()
        external = self.gravity.compensate(mean_raw, rot)
        self.wrench_seq += 1
        msg = wrench_message(external, rot, self.r_flange_sensor, self.sensor_in_flange_m,
                             seq=self.wrench_seq, t=time.monotonic(), tick=max(self.tick, 0))
        self._wrench_pub.put(msg)
        self.wrenches += 1

    # ------------------------------------------------------------------ stop

    def close(self) -> None:
        self.driver.shutdown()
        if self.client is not None:
            self.client.close()


def run(config: RobotUrConfig, svc: Service, backend: Backend) -> int:
    """Drive ``backend`` behind ``svc`` until stopped; 0 on a clean stop, 1 on a fault."""
    runner = RobotUrRunner(config, svc, backend)
    ft_thread = None
    # A thread waking for its period waits for the GIL up to the switch interval (5 ms by
    # default, more than half a 125 Hz period) while another thread runs: hand it over sooner.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(min(switch_interval, SWITCH_INTERVAL_S))
    try:
        runner.start()
        ft_thread = threading.Thread(target=runner.run_ft, name="robot_ur-ft", daemon=True)
        ft_thread.start()
        info = backend.controller
        log.info("running at %.0f Hz (%s backend; %s, PolyScope %s; kinematics %s), F/T %s, commands stale after "
                 "%.0f ms", runner.driver.frequency_hz, config.robot_ur.backend,
                 info.robot_model if info else "?", info.polyscope_version if info else "?",
                 config.robot_ur.arm.robot_model,
                 "off" if runner.client is None else
                 f"at {config.robot_ur.netft.publish_rate_hz or config.time.control_rate_hz:g} Hz",
                 runner.driver.stale_after_s * 1e3)
        runner.run_arm(config.robot_ur.max_run_s)
    except ArmError as exc:
        log.error("%s", exc)
        return 1
    except Exception:  # a bug or a broken dependency: the arm is stopped below, then report it
        log.exception("robot_ur failed at tick %d; stopping the arm", runner.tick)
        return 1
    finally:
        svc.stop()  # ends the F/T loop too
        if ft_thread is not None:
            ft_thread.join(timeout=2.0)
        runner.close()
        backend.close()
        sys.setswitchinterval(switch_interval)
    if runner.driver.fault is not None:
        log.error("stopped on a fault: %s", runner.driver.fault)
        return 1
    log.info("stopped at tick %d (%s)", runner.tick, {k: v for k, v in asdict(runner.driver.counters).items() if v})
    return 0


def main(config: RobotUrConfig) -> int:
    """Run ``afrg robot-ur`` until SIGTERM/SIGINT, ``robot_ur.max_run_s`` or a fault."""
    configure_logging(config.log_level)
    try:
        backend = build_backend(config)
    except (ArmError, RtdeMissing) as exc:
        log.error("%s", exc)
        return 1
    except ConfigError:
        raise  # the CLI prints configuration errors with the field
    with Service(SERVICE_NAME, config) as svc:
        return run(config, svc, backend)
