"""Fakes of the hardware this service drives, behind the interfaces the real driver uses.

* :class:`FakeRtdeControl` / :class:`FakeRtdeReceive` / :class:`FakeDashboard`: methods of
  ``ur_rtde``'s control and receive interfaces and dashboard client, with the real bindings'
  names and arity (tests/robot_ur/test_rtde_conformance.py checks them against ur_rtde). Every
  call is recorded (``.calls``); joint speeds sent with ``speedJ`` are integrated into ``q`` by
  a kinematic arm (:class:`FakeArm`: the leading axis ramps at the given acceleration, the
  others in proportion, like URScript's ``speedj``); errors, refusals and disconnects can be
  injected. They behave as ur_rtde 1.6.5 does where the driver depends on it: ``speedStop``
  blocks until the arm stands (v / a plus a handshake); ``getStepTime`` is 0 on a CB3 (the
  control script writes it on PolyScope >= 5.4 only); ``initPeriod`` / ``waitPeriod`` run on
  the steady clock with ``datetime.timedelta`` values and never catch up by themselves; the
  robot's watchdog, when not kicked in time, stops the control script (URScript
  ``rtde_set_watchdog(..., "stop")``), after which ``speedJ`` returns False.
* :class:`FakeNetFtServer`: a UDP server on 127.0.0.1 that speaks the real RDT packet format
  (:mod:`afrg_robot_ur.netft`), fed by a force-source callback, with knobs for packet loss,
  reordering, duplicates, a bad status word, malformed datagrams and going silent.
* :class:`SpringContactWorld`: a contact model for that callback: a spring between the TCP
  (forward kinematics of the fake arm's ``q``) and the workpiece's top, plus the tool's weight
  and a sensor offset, as the sensor would read them.
* :func:`build_fake_cell`: all of it wired together for ``robot_ur.backend = "fake"``.

Used by the tests and by demos (``afrg robot-ur --backend fake``).
"""

from __future__ import annotations

import datetime
import math
import random
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from afrg_shared.cell import HOME_Q_RAD, SURFACE_NORMAL, CellGeometry, tcp_in_flange

from .arm import ROBOT_MODE_RUNNING, SAFETY_MODE_NORMAL
from .netft import (CMD_SET_SOFTWARE_BIAS, CMD_START_REALTIME, CMD_STOP_STREAMING, RdtError, ToolGravity,
                    pack_record, parse_request, rpy_matrix, wrench_to_counts)


#: Versions a fake controller reports (dashboard ``PolyscopeVersion``) for each generation.
POLYSCOPE_VERSIONS = {"cb3": "3.15.7.106331", "e-series": "5.11.1.108318"}
#: The speedStop handshake of ur_rtde: command, script's ``stopj`` done, clear (about two robot steps).
SPEED_STOP_HANDSHAKE_PERIODS = 2
#: Methods of the fakes that are test knobs, not ur_rtde methods (the conformance test skips them).
TEST_HELPERS = frozenset({"fail", "refuse", "names", "count"})


class ManualClock:
    """A clock the test moves: ``clock()`` reads it, ``sleep_until(t)`` jumps to ``t``."""

    def __init__(self, start_s: float = 100.0) -> None:
        self.t = float(start_s)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s

    def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


def _real_sleep_until(t_s: float) -> None:
    delay = t_s - time.monotonic()
    if delay > 0:
        time.sleep(delay)


# --------------------------------------------------------------------------------------------
# The arm


class FakeArm:
    """Kinematic 6-joint arm following ``speedj``-like commands (thread-safe)."""

    def __init__(self, q0_rad: Sequence[float] = HOME_Q_RAD, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.q = np.array(q0_rad, dtype=float)
        self.qd = np.zeros(6)
        self.target = np.zeros(6)
        self.accel = 1.0
        self._t = clock()
        self._lock = threading.Lock()
        self.watchdog_min_hz = 0.0
        self.last_kick_s = -math.inf
        self.watchdog_trips = 0
        self.script_stopped = False  # the robot's watchdog stopped the control script

    def _advance_locked(self, now: float) -> None:
        dt = now - self._t
        if dt <= 0:
            return
        self._t = now
        if self.watchdog_min_hz > 0 and now - self.last_kick_s > 1.0 / self.watchdog_min_hz \
                and not self.script_stopped:
            # rtde_set_watchdog(..., "stop"): the program (ur_rtde's control script) is stopped
            self.target = np.zeros(6)
            self.watchdog_trips += 1
            self.script_stopped = True
        delta = self.target - self.qd
        lead = float(np.abs(delta).max())
        ramp_s = lead / self.accel if lead > 0 else 0.0
        if ramp_s <= dt:
            self.q += self.qd * ramp_s + 0.5 * delta * ramp_s + self.target * (dt - ramp_s)
            self.qd = self.target.copy()
        else:
            frac = dt / ramp_s
            self.q += self.qd * dt + 0.5 * delta * frac * dt
            self.qd = self.qd + delta * frac

    def command(self, qd: Sequence[float], acceleration: float) -> None:
        with self._lock:
            self._advance_locked(self.clock())
            self.target = np.array(qd, dtype=float)
            self.accel = max(float(acceleration), 1e-6)

    def kick(self) -> None:
        with self._lock:
            self._advance_locked(self.clock())  # a kick after the timeout comes too late
            self.last_kick_s = self.clock()

    def set_watchdog(self, min_hz: float) -> None:
        """The robot's watchdog from now on (``setWatchdog``): counts as a kick."""
        with self._lock:
            self._advance_locked(self.clock())
            self.last_kick_s = self.clock()
            self.watchdog_min_hz = min_hz

    def running(self) -> bool:
        """Whether the control script still runs (the watchdog checked up to now)."""
        with self._lock:
            self._advance_locked(self.clock())
            return not self.script_stopped

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            self._advance_locked(self.clock())
            return self.q.copy(), self.qd.copy()


class _Recorder:
    """Call log and fault injection shared by the two fake interfaces."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple]] = []
        self.connected = True
        self._fail: dict[str, list[BaseException]] = {}
        self._refuse: set[str] = set()

    def _call(self, name: str, *args):
        self.calls.append((name, args))
        queue = self._fail.get(name)
        if queue:
            raise queue.pop(0)

    def fail(self, method: str, exc: BaseException | None = None, times: int = 1) -> None:
        """The next ``times`` calls of ``method`` raise ``exc`` (ur_rtde raises RuntimeError)."""
        exc = exc or RuntimeError(f"injected failure of {method}")
        self._fail.setdefault(method, []).extend([exc] * times)

    def refuse(self, method: str, on: bool = True) -> None:
        """``method`` returns False (what ur_rtde does when the robot does not accept it)."""
        (self._refuse.add if on else self._refuse.discard)(method)

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]

    def count(self, method: str) -> int:
        return sum(1 for name, _ in self.calls if name == method)


class FakeRtdeControl(_Recorder):
    """``rtde_control.RTDEControlInterface`` for tests: records calls, drives a :class:`FakeArm`.

    Parameters
    ----------
    arm
        The kinematic arm commanded.
    frequency_hz
        The RTDE rate the interface was opened at (its period is ``waitPeriod``'s).
    generation
        ``cb3`` or ``e-series`` (``None``: e-Series above 125 Hz, else CB3); a CB3's
        ``getStepTime`` returns 0 as ur_rtde's does.
    sleep_until
        ``sleep_until(t)`` on the arm's clock (a :class:`ManualClock`'s in tests); the real
        monotonic sleep by default.
    """

    def __init__(self, arm: FakeArm, frequency_hz: float = 500.0, *, generation: str | None = None,
                 sleep_until: Callable[[float], None] | None = None) -> None:
        super().__init__()
        self.arm = arm
        self.frequency_hz = float(frequency_hz)
        self.generation = generation or ("e-series" if self.frequency_hz > 125.0 else "cb3")
        self._sleep_until = sleep_until or _real_sleep_until
        self.tcp: list[float] | None = None
        self.payload: tuple[float, list[float]] | None = None
        self.script_running = True
        self.speed_stop_durations: list[float] = []

    def _ok(self, name: str) -> bool:
        return self.connected and name not in self._refuse

    def _running(self) -> bool:
        return self.script_running and self.arm.running()

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def speedJ(self, qd, acceleration=0.5, time=0.0) -> bool:  # noqa: A002 (ur_rtde's argument name)
        self._call("speedJ", list(qd), acceleration, time)
        if not self._ok("speedJ") or not self._running():
            return False
        self.arm.command(qd, acceleration)
        return True

    def speedStop(self, a=10.0) -> bool:
        """Decelerate at ``a`` and return once the arm stands, as ur_rtde does: its script runs
        ``stopj(a)`` and the library waits for the script's "done" (v / a plus a handshake of
        :data:`SPEED_STOP_HANDSHAKE_PERIODS` robot steps). The watchdog is not kicked meanwhile."""
        self._call("speedStop", a)
        if not self.connected or not self._running():
            return False
        self.arm.command(np.zeros(6), a)
        _, qd = self.arm.read()
        duration = float(np.abs(qd).max()) / max(float(a), 1e-6) + SPEED_STOP_HANDSHAKE_PERIODS / self.frequency_hz
        self.speed_stop_durations.append(duration)
        self._sleep_until(self.arm.clock() + duration)
        return self._running()

    def initPeriod(self) -> datetime.timedelta:
        """The steady clock now (ur_rtde: ``std::chrono::steady_clock::now()``)."""
        self._call("initPeriod")
        return datetime.timedelta(seconds=self.arm.clock())

    def waitPeriod(self, t_cycle_start) -> None:
        """Sleep until ``t_cycle_start`` + one period in whole milliseconds, or return at once when
        that has passed (ur_rtde's ``RTDEUtility::waitPeriod``: no catch-up of its own)."""
        self._call("waitPeriod", t_cycle_start)
        if not isinstance(t_cycle_start, datetime.timedelta):  # pybind11 converts timedelta only
            raise TypeError(f"waitPeriod(): incompatible function arguments: {type(t_cycle_start).__name__}")
        end = t_cycle_start.total_seconds() + int(1000.0 / self.frequency_hz) / 1000.0
        if self.arm.clock() < end:
            self._sleep_until(end)

    def stopScript(self) -> None:
        self._call("stopScript")
        self.script_running = False

    def setTcp(self, tcp_offset) -> bool:
        self._call("setTcp", list(tcp_offset))
        self.tcp = list(tcp_offset)
        return self._ok("setTcp")

    def setPayload(self, mass, cog) -> bool:
        self._call("setPayload", mass, list(cog))
        self.payload = (mass, list(cog))
        return self._ok("setPayload")

    def getStepTime(self) -> float:
        """0 on a CB3 (the script's ``get_steptime`` is for PolyScope >= 5.4), else 1 / rate."""
        self._call("getStepTime")
        return 0.0 if self.generation == "cb3" else 1.0 / self.frequency_hz

    def setWatchdog(self, min_frequency=10.0) -> bool:
        self._call("setWatchdog", min_frequency)
        self.arm.set_watchdog(float(min_frequency))
        return self._ok("setWatchdog")

    def kickWatchdog(self) -> bool:
        self._call("kickWatchdog")
        self.arm.kick()
        return self._ok("kickWatchdog")

    def disconnect(self) -> None:
        self.connected = False


class FakeRtdeReceive(_Recorder):
    """``rtde_receive.RTDEReceiveInterface`` for tests: reads the :class:`FakeArm`.

    ``model`` (an :class:`afrg_robot_ur.model.ArmModel`) makes ``getActualTCPPose`` answer like
    the robot (UR base frame); without it the pose is zeros.
    """

    def __init__(self, arm: FakeArm, model=None) -> None:
        super().__init__()
        self.arm = arm
        self.model = model
        self.safety_mode = SAFETY_MODE_NORMAL
        self.robot_mode = ROBOT_MODE_RUNNING
        self.t0 = arm.clock()
        self.q_override: list[float] | None = None  # e.g. NaNs, to test the driver's checks
        #: what getActualTCPForce answers (UR base frame); a test sets it
        self.tcp_force: list[float] = [0.0] * 6

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def getActualQ(self) -> list[float]:
        self._call("getActualQ")
        q, _ = self.arm.read()
        return list(self.q_override) if self.q_override is not None else q.tolist()

    def getActualQd(self) -> list[float]:
        self._call("getActualQd")
        return self.arm.read()[1].tolist()

    def getActualTCPPose(self) -> list[float]:
        self._call("getActualTCPPose")
        if self.model is None:
            return [0.0] * 6
        return self.model.ur_base_pose(self.arm.read()[0])

    def getActualTCPForce(self) -> list[float]:
        self._call("getActualTCPForce")
        return list(self.tcp_force)

    def getTimestamp(self) -> float:
        self._call("getTimestamp")
        return self.arm.clock() - self.t0

    def getRobotMode(self) -> int:
        self._call("getRobotMode")
        return self.robot_mode

    def getSafetyMode(self) -> int:
        self._call("getSafetyMode")
        return self.safety_mode

    def disconnect(self) -> None:
        self.connected = False


class FakeDashboard(_Recorder):
    """``dashboard_client.DashboardClient`` for tests: a controller that reports ``robot_model``
    (``getRobotModel``) and ``polyscope_version`` (``polyscopeVersion``, the bare number as
    ur_rtde extracts it). ``fail("connect")`` makes it unreachable."""

    def __init__(self, polyscope_version: str = POLYSCOPE_VERSIONS["cb3"], robot_model: str = "UR5") -> None:
        super().__init__()
        self.polyscope_version = polyscope_version
        self.robot_model = robot_model
        self.connected = False

    def connect(self, timeout_ms=2000) -> None:
        self._call("connect", timeout_ms)
        self.connected = True

    def isConnected(self) -> bool:
        self._call("isConnected")
        return self.connected

    def polyscopeVersion(self) -> str:
        self._call("polyscopeVersion")
        self._check()
        return self.polyscope_version

    def getRobotModel(self) -> str:
        self._call("getRobotModel")
        self._check()
        return self.robot_model

    def disconnect(self) -> None:
        self._call("disconnect")
        self.connected = False

    def _check(self) -> None:
        if not self.connected:
            raise RuntimeError("Please connect to the dashboard server first")


# --------------------------------------------------------------------------------------------
# The F/T sensor


class FakeNetFtServer:
    """An RDT sensor on 127.0.0.1 (see the module docstring); start with :meth:`start`.

    Parameters
    ----------
    force_source
        ``force_source(t)`` -> fx fy fz (N) tx ty tz (N·m) the sensor reads at monotonic time
        ``t`` (before its software bias); zeros when None.
    port
        0 picks a free port (see :attr:`port`).
    rate_hz
        Records per second while streaming.
    """

    def __init__(self, force_source: Callable[[float], Sequence[float]] | None = None, *, port: int = 0,
                 rate_hz: float = 1000.0, counts_per_force: float = 1e6, counts_per_torque: float = 1e6,
                 ft_per_record: int = 4, seed: int = 0) -> None:
        self.force_source = force_source or (lambda t: np.zeros(6))
        self.rate_hz = float(rate_hz)
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        self.ft_per_record = ft_per_record
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", port))
        self.port = self._sock.getsockname()[1]
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # knobs
        self.loss_probability = 0.0
        self.silent = False
        self.status = 0
        self._drop = 0
        self._reorder = 0
        self._duplicate = 0
        self._corrupt = 0
        # state
        self.requests: list[tuple[int, int]] = []
        self.bad_requests = 0
        self.client: tuple[str, int] | None = None
        self.streaming = False
        self._remaining = 0  # records left of a finite request (0: endless)
        self.rdt_sequence = 0
        self.ft_sequence = 0
        self.sent = 0
        self.lost = 0
        self.bias = np.zeros(6)
        self._held: bytes | None = None

    # ---------------------------------------------------------------- knobs

    def drop_next(self, n: int = 1) -> None:
        """Lose the next ``n`` records (their sequence numbers are used up)."""
        with self._lock:
            self._drop += n

    def reorder_next(self) -> None:
        """Send the next two records in swapped order."""
        with self._lock:
            self._reorder += 1

    def duplicate_next(self) -> None:
        """Send the next record twice."""
        with self._lock:
            self._duplicate += 1

    def corrupt_next(self) -> None:
        """Send one datagram that is not an RDT record."""
        with self._lock:
            self._corrupt += 1

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> "FakeNetFtServer":
        self._thread = threading.Thread(target=self._run, name="fake-netft", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> "FakeNetFtServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---------------------------------------------------------------- the loop

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_t - time.monotonic()) if self.streaming else 0.05
            readable, _, _ = select.select([self._sock], [], [], timeout)
            if readable:
                self._on_request()
                continue
            if not self.streaming:
                next_t = time.monotonic()
                continue
            now = time.monotonic()
            if now < next_t:
                continue
            self._emit(now)
            next_t += period
            if now - next_t > 5 * period:  # descheduled: keep the rate, do not burst
                next_t = now + period

    def _on_request(self) -> None:
        try:
            data, sender = self._sock.recvfrom(64)
        except OSError:
            return
        try:
            command, count = parse_request(data)
        except RdtError:
            self.bad_requests += 1
            return
        with self._lock:
            self.requests.append((command, count))
            if command == CMD_START_REALTIME:
                self.client = sender
                self.streaming = True
                self._remaining = count
                self.rdt_sequence = 0  # each stream numbers its records from 1
            elif command == CMD_STOP_STREAMING:
                self.streaming = False
            elif command == CMD_SET_SOFTWARE_BIAS:
                self.bias = np.asarray(self.force_source(time.monotonic()), dtype=float)

    def _emit(self, now: float) -> None:
        with self._lock:
            self.rdt_sequence += 1
            self.ft_sequence += self.ft_per_record
            if self.silent or self.client is None:
                return
            reading = np.asarray(self.force_source(now), dtype=float) - self.bias
            record = pack_record(self.rdt_sequence, self.ft_sequence, self.status,
                                 wrench_to_counts(reading, self.counts_per_force, self.counts_per_torque))
            if self._remaining:
                self._remaining -= 1
                if self._remaining == 0:
                    self.streaming = False
            if self._drop or (self.loss_probability and self._rng.random() < self.loss_probability):
                self._drop = max(0, self._drop - 1)
                self.lost += 1
                return
            out: list[bytes] = []
            if self._corrupt:
                self._corrupt -= 1
                out.append(b"\x00" * 20)
            if self._held is not None:
                out += [record, self._held]
                self._held = None
            elif self._reorder:
                self._reorder -= 1
                self._held = record
            else:
                out.append(record)
                if self._duplicate:
                    self._duplicate -= 1
                    out.append(record)
            client = self.client
        for datagram in out:
            try:
                self._sock.sendto(datagram, client)
                self.sent += 1
            except OSError:
                pass  # the client went away; a later start request sets a new one


# --------------------------------------------------------------------------------------------
# The world


class SpringContactWorld:
    """What the fake sensor reads: contact spring + tool weight + offset + noise (sensor frame).

    The normal force is ``k * p + c * dp/dt`` for a penetration ``p`` of the TCP below the
    workpiece's top (no wear) while the TCP is over the edge, pushing the tool along
    :data:`~afrg_shared.cell.SURFACE_NORMAL`; it acts at the TCP, so the sensor also reads its
    torque. ``model`` must be this world's own :class:`~afrg_robot_ur.model.ArmModel` (the
    server thread calls it).
    """

    def __init__(self, arm: FakeArm, model, geometry: CellGeometry, gravity: ToolGravity, *,
                 sensor_offset_in_flange_m: Sequence[float] = (0.0, 0.0, 0.0),
                 stiffness_n_m: float = 20000.0, damping_n_s_m: float = 20.0,
                 offset: Sequence[float] = (0.0,) * 6, noise_n: float = 0.0, seed: int = 0) -> None:
        self.arm = arm
        self.model = model
        self.geometry = geometry
        self.gravity = gravity
        self.k = stiffness_n_m
        self.c = damping_n_s_m
        self.offset = np.asarray(offset, dtype=float)
        self.noise_n = noise_n
        self._rng = np.random.default_rng(seed)
        r_fs = gravity.r_fs
        # TCP in the sensor frame: p_f = r_fs p_s + o  =>  p_s = r_fs^T (p_f - o)
        self._tcp_in_sensor = r_fs.T @ (tcp_in_flange(geometry) - np.asarray(sensor_offset_in_flange_m, dtype=float))
        self._last: tuple[float, float] | None = None
        self.fn = 0.0
        self._lock = threading.Lock()

    def penetration_m(self, pos: np.ndarray) -> float:
        g = self.geometry
        over = (g.workpiece_start_x_m <= pos[0] <= g.workpiece_start_x_m + g.workpiece_length_m
                and abs(pos[1] - g.workpiece_y_m) <= 0.5 * g.workpiece_thickness_m + g.disc_thickness_m)
        return max(0.0, g.workpiece_top_z_m - float(pos[2])) if over else 0.0

    def sensor_wrench(self, t: float) -> np.ndarray:
        """The raw reading at time ``t`` (the force source of :class:`FakeNetFtServer`)."""
        q, _ = self.arm.read()
        with self._lock:
            pos, rot = self.model.tcp(q)
            pen = self.penetration_m(pos)
            rate = 0.0
            if self._last is not None and t > self._last[0]:
                rate = (pen - self._last[1]) / (t - self._last[0])
            self._last = (t, pen)
            self.fn = max(0.0, self.k * pen + self.c * rate) if pen > 0.0 else 0.0
            r_ws = rot @ self.gravity.r_fs
            f_s = r_ws.T @ (self.fn * np.asarray(SURFACE_NORMAL, dtype=float))
            contact = np.concatenate((f_s, np.cross(self._tcp_in_sensor, f_s)))
            noise = self._rng.standard_normal(6) * np.array([self.noise_n] * 3 + [self.noise_n * 0.02] * 3)
            return contact + self.gravity.weight(rot) + self.offset + noise


@dataclass
class FakeCell:
    """Everything of ``backend = "fake"``: stop it with :meth:`close`."""

    arm: FakeArm
    control: FakeRtdeControl
    receive: FakeRtdeReceive
    server: FakeNetFtServer
    world: SpringContactWorld
    dashboard: FakeDashboard

    def close(self) -> None:
        self.server.stop()


def build_fake_cell(settings, *, start_server: bool = True) -> FakeCell:
    """The fakes for a :class:`~afrg_robot_ur.config.RobotUrSettings`: a kinematic arm at the home
    pose with the kinematics of ``settings.arm`` (its controller's dashboard reporting that arm),
    a spring world and a NetFT server on loopback (started unless told not to)."""
    from .model import ArmModel

    fs, nf = settings.fake, settings.netft
    kinematics = settings.arm.kinematics()
    arm = FakeArm(HOME_Q_RAD)
    control = FakeRtdeControl(arm, settings.arm.rtde_frequency_hz or fs.rtde_frequency_hz,
                              generation=kinematics.generation)
    receive = FakeRtdeReceive(arm, ArmModel(settings.geometry, kinematics))
    dashboard = FakeDashboard(POLYSCOPE_VERSIONS[kinematics.generation], "UR5")
    gravity = ToolGravity(nf.tool_mass_kg, nf.tool_com_m, rpy_matrix(nf.sensor_rpy_in_flange_rad), nf.gravity_m_s2)
    world = SpringContactWorld(arm, ArmModel(settings.geometry, kinematics), settings.geometry, gravity,
                               sensor_offset_in_flange_m=nf.sensor_offset_in_flange_m,
                               stiffness_n_m=fs.contact_stiffness_n_m, damping_n_s_m=fs.contact_damping_n_s_m,
                               offset=fs.sensor_offset_n, noise_n=fs.force_noise_n, seed=fs.seed)
    server = FakeNetFtServer(world.sensor_wrench, rate_hz=fs.sensor_rate_hz, counts_per_force=nf.counts_per_force,
                             counts_per_torque=nf.counts_per_torque, seed=fs.seed)
    server.loss_probability = fs.packet_loss
    if start_server:
        server.start()
    return FakeCell(arm, control, receive, server, world, dashboard)
