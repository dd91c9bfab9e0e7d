"""The arm: the RTDE boundary and the fixed-period driver core. No Zenoh.

:class:`ArmControl` and :class:`ArmReceive` are the subset of ``ur_rtde``'s
``RTDEControlInterface`` and ``RTDEReceiveInterface`` the driver uses (same method names and
arguments), so the real objects satisfy them as they are (duck typing) and
:mod:`afrg_robot_ur.fakes` implements them for tests. :func:`connect_rtde` builds the real ones.

:class:`UrArmDriver` runs one control period per :meth:`~UrArmDriver.step`: read the joint
state, take the latest :class:`~afrg_shared.messages.JointCommand`, clamp it to the joint
speed limit (direction kept), limit its change to ``max_joint_acceleration * period`` and send
it with ``speedJ``. It stops the arm with ``speedStop`` instead

* when the latest command is older than ``stale_command_periods`` controller periods,
* when the command asks for ``safe_stop`` (the controller's safe state),
* on any exception or refusal from the interface (the fault latches; see :attr:`fault`),
* on :meth:`~UrArmDriver.shutdown` (followed by ``stopScript``).

Each of these acts in the period in which it is seen, i.e. within one period.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from afrg_shared.messages import JointCommand

from .config import CB3_RATE_HZ, E_SERIES_RATE_HZ, ArmSettings

log = logging.getLogger("afrg.robot_ur.arm")

#: RTDE ``safety_mode`` value of normal operation (1); anything else is a stop or a reduced mode.
SAFETY_MODE_NORMAL = 1
#: RTDE ``robot_mode`` value of a powered, running arm.
ROBOT_MODE_RUNNING = 7


@runtime_checkable
class ArmControl(Protocol):
    """The part of ``rtde_control.RTDEControlInterface`` the driver calls."""

    def speedJ(self, qd: Sequence[float], acceleration: float = 0.5, time: float = 0.0) -> bool: ...
    def speedStop(self, a: float = 10.0) -> Any: ...
    def initPeriod(self) -> Any: ...
    def waitPeriod(self, t_cycle_start: Any) -> Any: ...
    def stopScript(self) -> Any: ...
    def isConnected(self) -> bool: ...
    def setTcp(self, tcp_offset: Sequence[float]) -> bool: ...
    def setPayload(self, mass: float, cog: Sequence[float] = ...) -> bool: ...
    def getStepTime(self) -> float: ...
    def setWatchdog(self, min_frequency: float = 10.0) -> bool: ...
    def kickWatchdog(self) -> bool: ...


@runtime_checkable
class ArmReceive(Protocol):
    """The part of ``rtde_receive.RTDEReceiveInterface`` the driver reads."""

    def getActualQ(self) -> list[float]: ...
    def getActualQd(self) -> list[float]: ...
    def getActualTCPPose(self) -> list[float]: ...
    def getTimestamp(self) -> float: ...
    def isConnected(self) -> bool: ...
    def getRobotMode(self) -> int: ...
    def getSafetyMode(self) -> int: ...


class ArmError(RuntimeError):
    """The arm interface failed, refused a command or lost its connection."""


class RtdeMissing(ImportError):
    """``ur_rtde`` is not installed (it is an optional dependency of this service only)."""


@dataclass
class RtdeConnection:
    control: ArmControl
    receive: ArmReceive
    frequency_hz: float


def _import_rtde():
    try:
        import rtde_control  # noqa: PLC0415  (optional dependency, imported on use)
        import rtde_receive  # noqa: PLC0415
    except ImportError as exc:
        raise RtdeMissing(
            "robot_ur.backend = 'rtde' needs the ur_rtde package, which is not installed: "
            "pip install 'afrg-robot-ur[rtde]' (or pip install ur-rtde); "
            f"use robot_ur.backend = 'fake' to run without an arm ({exc})") from None
    return rtde_control, rtde_receive


def detect_rate_hz(step_time_s: float) -> float:
    """The RTDE rate of a controller whose robot time step is ``step_time_s`` (getStepTime)."""
    if not (isinstance(step_time_s, (int, float)) and math.isfinite(step_time_s) and step_time_s > 0):
        raise ArmError(f"the robot reported a step time of {step_time_s!r}; set robot_ur.arm.rtde_frequency_hz "
                       "(125 for a CB3, 500 for an e-Series)")
    rate = 1.0 / step_time_s
    # the two generations are far apart: take the nearer one rather than a jittery figure
    return E_SERIES_RATE_HZ if abs(rate - E_SERIES_RATE_HZ) < abs(rate - CB3_RATE_HZ) else CB3_RATE_HZ


def connect_rtde(settings: ArmSettings, *, modules=None) -> RtdeConnection:
    """Connect ``ur_rtde``'s control and receive interfaces to ``settings.host``.

    ``rtde_frequency_hz = 0`` lets ur_rtde pick the controller's native rate (its ``-1``) and then
    reads it back from ``getStepTime()``: 125 Hz on a CB3, 500 Hz on an e-Series.
    ``modules`` replaces the ``(rtde_control, rtde_receive)`` modules (tests).
    """
    rtde_control, rtde_receive = modules if modules is not None else _import_rtde()
    frequency = settings.rtde_frequency_hz or -1.0
    try:
        control = rtde_control.RTDEControlInterface(settings.host, frequency)
        receive = rtde_receive.RTDEReceiveInterface(settings.host, frequency)
    except RuntimeError as exc:  # ur_rtde raises RuntimeError when the robot is not reachable
        raise ArmError(f"cannot connect to the UR controller at {settings.host}: {exc} (is it on, in remote "
                       "control, and is the RTDE port 30004 reachable?)") from None
    rate = settings.rtde_frequency_hz or detect_rate_hz(control.getStepTime())
    return RtdeConnection(control, receive, float(rate))


# --------------------------------------------------------------------------------------------
# The driver core


@dataclass
class ArmState:
    """What the arm reported in one period."""

    t_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray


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
    speedj_calls: int = 0
    clamped: int = 0
    rate_limited: int = 0
    stale_stops: int = 0
    safe_stops: int = 0
    interface_errors: int = 0
    speed_stop_calls: int = 0
    speed_stop_errors: int = 0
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

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Check the connection, send TCP, payload and the robot-side watchdog."""
        if not self.control.isConnected() or not self.receive.isConnected():
            raise ArmError("the RTDE interfaces are not connected")
        s = self.settings
        if s.set_tcp:
            pose = [*self.tcp_in_flange_m.tolist(), 0.0, 0.0, 0.0]
            if self.control.setTcp(pose) is False:
                raise ArmError(f"the robot refused setTcp({pose})")
        if self.control.setPayload(s.payload_mass_kg, list(s.payload_cog_m)) is False:
            raise ArmError(f"the robot refused setPayload({s.payload_mass_kg}, {list(s.payload_cog_m)})")
        if self._watchdog and self.control.setWatchdog(s.robot_watchdog_min_hz) is False:
            raise ArmError(f"the robot refused setWatchdog({s.robot_watchdog_min_hz})")

    def shutdown(self) -> None:
        """Stop the arm and end the RTDE control script; both are tried whatever fails."""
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
        """One period on the robot's clock: ``initPeriod``, :meth:`step`, ``waitPeriod``."""
        t0 = self.control.initPeriod()
        out = self.step()
        self.control.waitPeriod(t0)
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
        return ArmState(self.clock(), q, dq)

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
        """Stop for ``kind`` ("stale" or "safe_stop"); speedStop once per change of kind."""
        if kind != self._stop_kind:
            if not self.stopped:
                log.warning("arm stopped: %s", reason)
            self._speed_stop()
            if kind == "stale":
                self.counters.stale_stops += 1
            else:
                self.counters.safe_stops += 1
            self._stop_kind = kind
        self.stopped = True
        self.stop_reason = reason
        self._sent = np.zeros(6)

    def _speed_stop(self) -> None:
        self.counters.speed_stop_calls += 1
        try:
            self.control.speedStop(self.settings.stop_deceleration_rad_s2)
        except Exception as exc:  # nothing more can be done from here; the robot watchdog remains
            self.counters.speed_stop_errors += 1
            log.error("speedStop failed: %r", exc)

    def _on_error(self, exc: Exception) -> None:
        self.counters.interface_errors += 1
        self.fault = f"arm interface error: {exc}"
        log.error("%s; stopping the arm", self.fault)
        self._speed_stop()
        self.stopped = True
        self._stop_kind = "fault"
        self.stop_reason = self.fault
        self._sent = np.zeros(6)
