"""The arm: the RTDE boundary and the fixed-period driver core. No Zenoh.

:class:`ArmControl`, :class:`ArmReceive` and :class:`ArmDashboard` are the subset of ``ur_rtde``'s
``RTDEControlInterface``, ``RTDEReceiveInterface`` and ``DashboardClient`` the service uses
(same method names and arity, checked against the real bindings by
tests/robot_ur/test_rtde_conformance.py), so the real objects satisfy them as they are (duck
typing) and :mod:`afrg_robot_ur.fakes` implements them for tests. :func:`connect_rtde` builds
the real ones.

:class:`UrArmDriver` runs one control period per :meth:`~UrArmDriver.step`: read the joint
state, take the latest :class:`~afrg_shared.messages.JointCommand`, clamp it to the joint
speed limit (direction kept), limit its change to ``max_joint_acceleration * period`` and send
it with ``speedJ``. It stops the arm instead

* when the latest command is older than ``stale_command_periods`` controller periods,
* when the command asks for ``safe_stop`` (the controller's safe state),
* on any exception or refusal from the interface (the fault latches; see :attr:`fault`),
* on :meth:`~UrArmDriver.shutdown` (followed by ``stopScript``).

A stale or safe stop starts in the period in which it is seen and does not block the loop:
``speedJ(0, stop_deceleration)`` every period until the arm stands, then one ``speedStop``
(which in ur_rtde blocks until the arm stands still: done at rest, it returns at once). States
keep being read and published and the robot's watchdog kicked throughout. A fault and the
shutdown use ``speedStop`` directly, the watchdog kicked just before.

Periods: ur_rtde's ``initPeriod`` returns the PC's steady clock (``datetime.timedelta``) and
``waitPeriod(t)`` sleeps until ``t + period`` (whole milliseconds), or returns at once when that
is past: by itself it never catches up after an overrun. The driver keeps its own schedule
(start + n periods) and passes the scheduled start, so a late period is followed by a shorter
one; more than one whole period behind, it resynchronises (counted in ``missed_periods``).
"""

from __future__ import annotations

import datetime
import logging
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from afrg_shared.messages import JointCommand
from afrg_shared.ur5 import ROBOT_KINEMATICS

from .config import NATIVE_RATE_HZ, ArmSettings

log = logging.getLogger("afrg.robot_ur.arm")

#: RTDE ``safety_mode`` value of normal operation (1); anything else is a stop or a reduced mode.
SAFETY_MODE_NORMAL = 1
#: RTDE ``robot_mode`` value of a powered, running arm.
ROBOT_MODE_RUNNING = 7
#: Below this measured joint speed (rad/s, every joint) a decelerating arm counts as standing.
AT_REST_RAD_S = 0.005


@runtime_checkable
class ArmControl(Protocol):
    """The part of ``rtde_control.RTDEControlInterface`` the driver calls."""

    def speedJ(self, qd: Sequence[float], acceleration: float = 0.5, time: float = 0.0) -> bool: ...
    def speedStop(self, a: float = 10.0) -> bool: ...
    def initPeriod(self) -> datetime.timedelta: ...
    def waitPeriod(self, t_cycle_start: datetime.timedelta) -> None: ...
    def stopScript(self) -> None: ...
    def isConnected(self) -> bool: ...
    def setTcp(self, tcp_offset: Sequence[float]) -> bool: ...
    def setPayload(self, mass: float, cog: Sequence[float]) -> bool: ...
    def setWatchdog(self, min_frequency: float = 10.0) -> bool: ...
    def kickWatchdog(self) -> bool: ...


@runtime_checkable
class ArmReceive(Protocol):
    """The part of ``rtde_receive.RTDEReceiveInterface`` the driver reads."""

    def getActualQ(self) -> list[float]: ...
    def getActualQd(self) -> list[float]: ...
    def getActualTCPPose(self) -> list[float]: ...
    def getActualTCPForce(self) -> list[float]: ...
    def isConnected(self) -> bool: ...
    def getSafetyMode(self) -> int: ...


@runtime_checkable
class ArmDashboard(Protocol):
    """The part of ``dashboard_client.DashboardClient`` (TCP 29999) read at start."""

    def connect(self, timeout_ms: int = 2000) -> None: ...
    def isConnected(self) -> bool: ...
    def polyscopeVersion(self) -> str: ...
    def getRobotModel(self) -> str: ...
    def disconnect(self) -> None: ...


class ArmError(RuntimeError):
    """The arm interface failed, refused a command or lost its connection."""


class RtdeMissing(ImportError):
    """``ur_rtde`` is not installed (it is an optional dependency of this service only)."""


@dataclass
class RtdeConnection:
    control: ArmControl
    receive: ArmReceive
    frequency_hz: float
    controller: "ControllerInfo"


def _import_rtde():
    try:
        import dashboard_client  # noqa: PLC0415  (optional dependency, imported on use)
        import rtde_control  # noqa: PLC0415
        import rtde_receive  # noqa: PLC0415
    except ImportError as exc:
        raise RtdeMissing(
            "robot_ur.backend = 'rtde' needs the ur_rtde package, which is not installed: "
            "pip install 'afrg-robot-ur[rtde]' (or pip install ur-rtde); "
            f"use robot_ur.backend = 'fake' to run without an arm ({exc})") from None
    return rtde_control, rtde_receive, dashboard_client


# --------------------------------------------------------------------------------------------
# What the controller is: generation (rate) and model, from the dashboard server


@dataclass(frozen=True)
class ControllerInfo:
    """What the UR controller's dashboard server reports.

    Parameters
    ----------
    polyscope_version
        ``polyscopeVersion()``, e.g. ``"3.15.7.106331"`` (CB3) or ``"5.11.1.108318"`` (e-Series).
    robot_model
        ``getRobotModel()``, e.g. ``"UR5"`` (the dashboard names the size, not the generation).
    """

    polyscope_version: str
    robot_model: str

    @property
    def major(self) -> int:
        match = re.search(r"(\d+)\.\d+", self.polyscope_version)
        if match is None:
            raise ArmError(f"the UR dashboard server reported PolyScope version {self.polyscope_version!r}, "
                           "which is not a version number")
        return int(match.group(1))

    @property
    def generation(self) -> str:
        """``cb3`` for PolyScope 3, ``e-series`` for PolyScope 5 and later."""
        major = self.major
        if major == 3:
            return "cb3"
        if major >= 5:
            return "e-series"
        raise ArmError(f"PolyScope {self.polyscope_version} is neither a CB3 (3.x) nor an e-Series (5.x) controller")

    @property
    def size(self) -> str:
        """The arm's size as ``ur5``, ``ur10``... (``UR5`` and ``UR5e`` both give ``ur5``)."""
        text = self.robot_model.strip().lower()
        match = re.search(r"ur\s*(\d+)", text)
        return f"ur{match.group(1)}" if match else text


def read_controller_info(dashboard: ArmDashboard, host: str) -> ControllerInfo:
    """Ask the dashboard server for the PolyScope version and the robot model."""
    try:
        dashboard.connect()
        info = ControllerInfo(str(dashboard.polyscopeVersion()), str(dashboard.getRobotModel()))
    except RuntimeError as exc:  # ur_rtde raises RuntimeError (boost system errors) on no connection
        raise ArmError(f"cannot read the UR controller's version over its dashboard server at {host}:29999 "
                       f"({exc}): enable the dashboard server on the pendant (e-Series: Settings > "
                       "Security > Services) and check the network") from None
    finally:
        try:
            dashboard.disconnect()
        except Exception:  # noqa: BLE001  (the answer is what matters)
            pass
    info.generation  # noqa: B018  (raises on a version that is not a UR controller's)
    return info


def check_controller(settings: ArmSettings, info: ControllerInfo) -> float:
    """The RTDE rate for ``settings`` on the controller ``info`` describes; raise :class:`ArmError`
    when the configured robot model is not the arm the controller reports or the configured rate
    exceeds the controller's."""
    expected = ROBOT_KINEMATICS[settings.robot_model]
    if info.generation != expected.generation or info.size != "ur5":
        raise ArmError(
            f"robot_ur.arm.robot_model = {settings.robot_model!r} (a {expected.generation} UR5) but the "
            f"controller reports a {info.robot_model!r} on PolyScope {info.polyscope_version} "
            f"({info.generation}): the kinematics would be wrong, refusing to start; set "
            "robot_ur.arm.robot_model to the arm you have")
    native = NATIVE_RATE_HZ[info.generation]
    rate = settings.rtde_frequency_hz or native
    if rate > native:
        raise ArmError(f"robot_ur.arm.rtde_frequency_hz = {rate:g}: a {info.generation} controller "
                       f"(PolyScope {info.polyscope_version}) runs RTDE at {native:g} Hz at most")
    return float(rate)


def connect_rtde(settings: ArmSettings, *, modules=None) -> RtdeConnection:
    """Connect to the UR controller at ``settings.host``.

    First the dashboard server: its PolyScope version gives the generation (CB3 125 Hz,
    e-Series 500 Hz), checked against ``robot_model`` (:func:`check_controller`); then the
    control and receive interfaces at that rate (``rtde_frequency_hz`` when set). Not
    ``getStepTime()``: it returns 0 on a CB3 (ur_rtde's control script writes that register on
    PolyScope >= 5.4 only) and may on a fresh e-Series script. ``modules`` replaces the
    ``(rtde_control, rtde_receive, dashboard_client)`` modules (tests).
    """
    rtde_control, rtde_receive, dashboard_client = modules if modules is not None else _import_rtde()
    info = read_controller_info(dashboard_client.DashboardClient(settings.host), settings.host)
    rate = check_controller(settings, info)
    try:
        control = rtde_control.RTDEControlInterface(settings.host, rate)
        receive = rtde_receive.RTDEReceiveInterface(settings.host, rate)
    except RuntimeError as exc:  # ur_rtde raises RuntimeError when the robot is not reachable
        raise ArmError(f"cannot connect to the UR controller at {settings.host}: {exc} (is it on, in remote "
                       "control, and is the RTDE port 30004 reachable?)") from None
    return RtdeConnection(control, receive, rate, info)


# --------------------------------------------------------------------------------------------
# The driver core


@dataclass
class ArmState:
    """What the arm reported in one period."""

    t_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    #: the controller's TCP wrench estimate [Fx, Fy, Fz, Tx, Ty, Tz] in its base frame
    #: (``getActualTCPForce``); None when not read or not a finite 6-vector
    tcp_force: np.ndarray | None = None


@dataclass
class ArmStep:
    """Outcome of one :meth:`UrArmDriver.step`."""

    state: ArmState | None  # None when the interface failed this period
    command_rad_s: np.ndarray | None  # what speedJ got (None: stopped or faulted)
    stopped: bool
    reason: str = ""  # why it is stopped ("" while moving)


@dataclass
class DriverCounters:
    """Per-driver event counts (served in the service's stats)."""

    periods: int = 0
    commands: int = 0
    invalid_tcp_force: int = 0
    speedj_calls: int = 0
    clamped: int = 0
    rate_limited: int = 0
    stale_stops: int = 0
    safe_stops: int = 0
    interface_errors: int = 0
    speed_stop_calls: int = 0
    speed_stop_errors: int = 0
    stop_ramps: int = 0  # stale / safe stops decelerated with speedJ(0) before speedStop
    overruns: int = 0  # periods whose work took longer than one period (the next one is shorter)
    missed_periods: int = 0  # periods skipped when more than one whole period behind
    invalid_state: int = 0
    safety_mode_changes: int = 0


class UrArmDriver:
    """Fixed-period joint-velocity driver (see the module docstring).

    Parameters
    ----------
    control, receive
        ``ur_rtde`` interfaces (or fakes with the same methods).
    settings
        The ``robot_ur.arm`` section.
    frequency_hz
        Arm period rate (125 CB3, 500 e-Series).
    command_period_s
        Period of the controller sending the commands (``1 / time.control_rate_hz``); a command
        older than ``settings.stale_command_periods`` of these stops the arm.
    tcp_in_flange_m
        TCP offset sent with ``setTcp`` (orientation = the flange's).
    clock
        Monotonic clock of command arrival and staleness.
    """

    def __init__(self, control: ArmControl, receive: ArmReceive, settings: ArmSettings, *,
                 frequency_hz: float, command_period_s: float, tcp_in_flange_m: Sequence[float],
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (frequency_hz > 0 and math.isfinite(frequency_hz)):
            raise ValueError(f"frequency_hz = {frequency_hz!r} must be a positive number")
        self.control = control
        self.receive = receive
        self.settings = settings
        self.frequency_hz = float(frequency_hz)
        self.period_s = 1.0 / self.frequency_hz
        self.stale_after_s = settings.stale_command_periods * float(command_period_s)
        self.tcp_in_flange_m = np.asarray(tcp_in_flange_m, dtype=float).reshape(3)
        self.clock = clock
        self.counters = DriverCounters()
        self._lock = threading.Lock()
        self._latest: JointCommand | None = None
        self._latest_arrival_s = -math.inf
        self._sent = np.zeros(6)  # last speed sent with speedJ (the rate limiter's reference)
        self.stopped = True  # nothing commanded yet: the arm stands
        self.stop_reason = "no command yet"
        self._stop_kind: str | None = "idle"
        self.fault: str | None = None
        self.safety_mode: int | None = None
        self.last_state: ArmState | None = None
        self._watchdog = settings.robot_watchdog_min_hz > 0
        self._ramping = False  # a stale / safe stop decelerating with speedJ(0)
        self._ramp_deadline_s = math.inf
        self._schedule: datetime.timedelta | None = None  # start of the current period (initPeriod's clock)
        self._period_td = datetime.timedelta(seconds=self.period_s)

    # ------------------------------------------------------------------ lifecycle

    def start(self, *, watchdog: bool = True) -> None:
        """Check the connection, send TCP, payload and (unless told not to) the robot-side watchdog.

        The watchdog stops the control script when it is not kicked for ``1 / min_hz`` — from
        the moment it is set: anything slow between :meth:`start` and the first period (a tare)
        must come first, or :meth:`start_watchdog` be called just before the loop.
        """
        if not self.control.isConnected() or not self.receive.isConnected():
            raise ArmError("the RTDE interfaces are not connected")
        s = self.settings
        if s.set_tcp:
            pose = [*self.tcp_in_flange_m.tolist(), 0.0, 0.0, 0.0]
            if self.control.setTcp(pose) is False:
                raise ArmError(f"the robot refused setTcp({pose})")
        if self.control.setPayload(s.payload_mass_kg, list(s.payload_cog_m)) is False:
            raise ArmError(f"the robot refused setPayload({s.payload_mass_kg}, {list(s.payload_cog_m)})")
        if watchdog:
            self.start_watchdog()

    def start_watchdog(self) -> None:
        """``setWatchdog(robot_watchdog_min_hz)`` (nothing when 0); kicked every period from now on."""
        s = self.settings
        if self._watchdog and self.control.setWatchdog(s.robot_watchdog_min_hz) is False:
            raise ArmError(f"the robot refused setWatchdog({s.robot_watchdog_min_hz})")

    def shutdown(self) -> None:
        """Stop the arm and end the RTDE control script; both are tried whatever fails."""
        self._ramping = False
        self._speed_stop()
        self.stopped = True
        self._stop_kind = "shutdown"
        self.stop_reason = "shutdown"
        try:
            self.control.stopScript()
        except Exception as exc:  # the link may already be gone: the stop above is what matters
            log.warning("stopScript failed: %r", exc)

    # ------------------------------------------------------------------ commands (any thread)

    def submit(self, cmd: JointCommand) -> None:
        """The latest command from the controller; stamped with its arrival time."""
        now = self.clock()
        with self._lock:
            self._latest = cmd
            self._latest_arrival_s = now
            self.counters.commands += 1

    # ------------------------------------------------------------------ one period

    def run_period(self) -> ArmStep:
        """One period on the PC's steady clock: ``initPeriod``, :meth:`step`, ``waitPeriod``.

        ``waitPeriod`` is given this period's scheduled start (the previous one plus a period),
        not the time it began, so an overrun is caught up by a shorter next period; more than
        one whole period behind, the schedule restarts from now (see the module docstring).
        """
        now = self.control.initPeriod()
        if self._schedule is None:
            self._schedule = now
        else:
            self._schedule += self._period_td
            behind = now - self._schedule
            if behind >= self._period_td:
                self.counters.missed_periods += int(behind / self._period_td)
                self._schedule = now
        out = self.step()
        if self.control.initPeriod() - self._schedule > self._period_td:
            self.counters.overruns += 1
        self.control.waitPeriod(self._schedule)
        return out

    def step(self) -> ArmStep:
        """Read the state, then move, hold or stop the arm for this period (never raises)."""
        self.counters.periods += 1
        if self.fault is not None:
            return ArmStep(None, None, True, self.fault)
        try:
            state = self._read_state()
            self.last_state = state
            if self._watchdog:
                self.control.kickWatchdog()
            with self._lock:
                cmd, arrival = self._latest, self._latest_arrival_s
            now = self.clock()
            if cmd is None:
                return ArmStep(state, None, True, self.stop_reason)
            if cmd.safe_stop:
                self._stop("safe_stop", "the controller asked for a safe stop")
                return ArmStep(state, None, True, self.stop_reason)
            if now - arrival > self.stale_after_s:
                self._stop("stale", f"the latest command is {1e3 * (now - arrival):.0f} ms old "
                                    f"(limit {1e3 * self.stale_after_s:.0f} ms)")
                return ArmStep(state, None, True, self.stop_reason)
            if self.stopped:  # resume from what the arm does now (it may still be decelerating)
                self._sent = state.dq_rad_s.copy()
                self._ramping = False
            dq = self._limit(np.asarray(cmd.dq_rad_s, dtype=float))
            ok = self.control.speedJ(dq.tolist(), self.settings.max_joint_acceleration_rad_s2, self.period_s)
            self.counters.speedj_calls += 1
            if ok is False:
                raise ArmError("the robot refused speedJ (protective stop, or the RTDE script is not running)")
            self._sent = dq
            self.stopped = False
            self._stop_kind = None
            self.stop_reason = ""
            return ArmStep(state, dq, False)
        except Exception as exc:  # any failure of the link or the robot: stop and latch
            self._on_error(exc)
            return ArmStep(None, None, True, self.fault or "")

    # ------------------------------------------------------------------ internals

    def _read_state(self) -> ArmState:
        if not self.receive.isConnected() or not self.control.isConnected():
            raise ArmError("the RTDE connection to the robot was lost")
        q = np.asarray(self.receive.getActualQ(), dtype=float)
        dq = np.asarray(self.receive.getActualQd(), dtype=float)
        if q.shape != (6,) or dq.shape != (6,) or not (np.isfinite(q).all() and np.isfinite(dq).all()):
            self.counters.invalid_state += 1
            raise ArmError(f"the robot reported an invalid joint state q={q.tolist()} dq={dq.tolist()}")
        mode = self.receive.getSafetyMode()
        if mode != self.safety_mode:
            if self.safety_mode is not None:
                self.counters.safety_mode_changes += 1
                log.warning("robot safety mode changed from %s to %s", self.safety_mode, mode)
            self.safety_mode = mode
        return ArmState(self.clock(), q, dq, self._read_tcp_force())

    def _read_tcp_force(self) -> np.ndarray | None:
        """The robot's own TCP wrench estimate; a malformed one is counted and left out (a coarse
        safety channel: its absence must not stop the arm)."""
        if not self.settings.publish_tcp_force:
            return None
        raw = self.receive.getActualTCPForce()  # a failing call is the RTDE link's failure: it stops the arm
        try:
            force = np.asarray(raw, dtype=float).reshape(-1)
        except (TypeError, ValueError):  # not numbers
            force = np.zeros(0)
        if force.shape != (6,) or not np.isfinite(force).all():
            self.counters.invalid_tcp_force += 1
            return None
        return force

    def _limit(self, dq: np.ndarray) -> np.ndarray:
        """Clamp to the speed limit (direction kept), then limit the change per period."""
        s = self.settings
        peak = float(np.abs(dq).max())
        if peak > s.max_joint_speed_rad_s:
            dq = dq * (s.max_joint_speed_rad_s / peak)
            self.counters.clamped += 1
        delta = dq - self._sent
        max_delta = s.max_joint_acceleration_rad_s2 * self.period_s
        worst = float(np.abs(delta).max())
        if worst > max_delta * (1.0 + 1e-12):
            # scale the whole change: the TCP keeps moving along the commanded direction
            dq = self._sent + delta * (max_delta / worst)
            self.counters.rate_limited += 1
        return dq

    def _stop(self, kind: str, reason: str) -> None:
        """Stop for ``kind`` ("stale" or "safe_stop") without blocking the loop.

        From the period the condition is seen: ``speedJ(0, stop_deceleration, period)`` every
        period while the arm decelerates (the loop keeps reading, publishing and kicking the
        watchdog), then one ``speedStop`` once it stands (measured speeds below
        :data:`AT_REST_RAD_S`, or the deceleration time from the speed at the stop has passed
        twice over). ur_rtde's ``speedStop`` blocks until the arm stands still (v / a plus a
        handshake, 0.1 s from 1 rad/s at 10 rad/s²): called at rest, it returns at once.
        """
        a = self.settings.stop_deceleration_rad_s2
        if kind != self._stop_kind:
            if not self.stopped:
                log.warning("arm stopped: %s", reason)
            if kind == "stale":
                self.counters.stale_stops += 1
            else:
                self.counters.safe_stops += 1
            self._stop_kind = kind
            if not self._ramping:
                speed = float(np.abs(self.last_state.dq_rad_s).max()) if self.last_state is not None else 0.0
                self._ramping = True
                self._ramp_deadline_s = self.clock() + 2.0 * speed / a + 2.0 * self.period_s
                self.counters.stop_ramps += 1
        self.stopped = True
        self.stop_reason = reason
        self._sent = np.zeros(6)
        if not self._ramping:
            return
        standing = self.last_state is not None and float(np.abs(self.last_state.dq_rad_s).max()) < AT_REST_RAD_S
        if standing or self.clock() >= self._ramp_deadline_s:
            self._ramping = False
            self._speed_stop()
            return
        if self.control.speedJ([0.0] * 6, a, self.period_s) is False:
            raise ArmError("the robot refused speedJ while stopping (protective stop, or the RTDE script "
                           "is not running)")
        self.counters.speedj_calls += 1

    def _speed_stop(self) -> None:
        """``speedStop``, which blocks until the arm stands: kick the watchdog just before."""
        self.counters.speed_stop_calls += 1
        try:
            if self._watchdog:
                self.control.kickWatchdog()
            self.control.speedStop(self.settings.stop_deceleration_rad_s2)
        except Exception as exc:  # nothing more can be done from here; the robot watchdog remains
            self.counters.speed_stop_errors += 1
            log.error("speedStop failed: %r", exc)

    def _on_error(self, exc: Exception) -> None:
        self.counters.interface_errors += 1
        self.fault = f"arm interface error: {exc}"
        log.error("%s; stopping the arm", self.fault)
        self._ramping = False
        self._speed_stop()
        self.stopped = True
        self._stop_kind = "fault"
        self.stop_reason = self.fault
        self._sent = np.zeros(6)
