"""Typed configuration of ``afrg robot-ur`` (the ``[robot_ur]`` section of a cell config).

Units are in the field names. The TCP (the disc's contact point) is not a setting of its own:
it is :func:`afrg_shared.cell.tcp_in_flange` of ``robot_ur.geometry``, the same definition the
controller uses for ``controller.geometry``, so the two must hold the same tool values (a cell
config file with one ``[controller.geometry]`` and one ``[robot_ur.geometry]`` table).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from afrg_shared.cell import CellGeometry
from afrg_shared.config import ConfigError, RuntimeSettings, section, setting
from afrg_shared.ur5 import ROBOT_KINEMATICS, ROBOT_MODELS, DhKinematics, arm_kinematics

BACKENDS = ("rtde", "fake")
TARE_MODES = ("local", "device", "none")
#: RTDE rates of the two controller generations: CB3 (UR5) and e-Series (UR5e).
CB3_RATE_HZ = 125.0
E_SERIES_RATE_HZ = 500.0
#: The highest RTDE rate of each controller generation (what rtde_frequency_hz = 0 runs at).
NATIVE_RATE_HZ = {"cb3": CB3_RATE_HZ, "e-series": E_SERIES_RATE_HZ}


def _check_len(path: str, value: tuple, n: int) -> None:
    if len(value) != n:
        raise ConfigError(f"{path} = {list(value)!r} must have {n} entries")


@dataclass(frozen=True)
class ArmSettings:
    """The arm over RTDE (``ur_rtde``'s control and receive interfaces)."""

    host: str = setting("", help="IP address or host name of the UR controller (backend = rtde)")
    robot_model: str = setting(
        "ur5", choices=ROBOT_MODELS,
        help="the arm: ur5 (CB3, PolyScope 3) or ur5e (e-Series, PolyScope 5); selects the nominal "
             "kinematics and is checked at start against the model and version the controller reports")
    dh_a_m: tuple[float, ...] = setting(
        (), lo=-2.0, hi=2.0, help="calibrated DH link lengths a1..a6 (m); empty = robot_model's nominal")
    dh_d_m: tuple[float, ...] = setting(
        (), lo=-2.0, hi=2.0, help="calibrated DH offsets d1..d6 (m); empty = robot_model's nominal")
    dh_alpha_rad: tuple[float, ...] = setting(
        (), lo=-math.pi, hi=math.pi, help="calibrated DH twists alpha1..alpha6 (rad); empty = nominal")
    dh_theta_rad: tuple[float, ...] = setting(
        (), lo=-math.pi, hi=math.pi, help="calibrated joint-angle offsets theta1..theta6 (rad); empty = zeros")
    rtde_frequency_hz: float = setting(
        0.0, lo=0.0, hi=500.0,
        help="RTDE / control loop rate; 0 = the controller's native rate from the PolyScope version the "
             "dashboard server reports (125 Hz on a CB3, 500 Hz on an e-Series); above the native rate is refused")
    stale_command_periods: int = setting(
        3, lo=1, hi=100,
        help="stop the arm (speedStop) when the latest JointCommand is older than this many "
             "periods of time.control_rate_hz (the rate the controller sends at)")
    max_joint_speed_rad_s: float = setting(1.0, lo=0.01, hi=3.14,
                                           help="commands are scaled down (direction kept) to this")
    max_joint_acceleration_rad_s2: float = setting(
        8.0, lo=0.1, hi=40.0,
        help="per-period change of the commanded joint speeds is limited to this times the period "
             "(also speedJ's acceleration argument)")
    stop_deceleration_rad_s2: float = setting(10.0, lo=0.1, hi=40.0, help="speedStop(a)")
    robot_watchdog_min_hz: float = setting(
        10.0, lo=0.0, hi=500.0,
        help="ur_rtde setWatchdog: the robot stops on its own when this process stops kicking it "
             "for longer than 1/this (0 = off)")
    payload_mass_kg: float = setting(1.2, lo=0.0, hi=5.0,
                                     help="everything on the flange: F/T sensor + tool (setPayload)")
    payload_cog_m: tuple[float, ...] = setting((0.0, 0.0, 0.05), lo=-0.5, hi=0.5,
                                               help="centre of gravity of the payload, flange frame")
    set_tcp: bool = setting(True, help="send the TCP of robot_ur.geometry to the robot (setTcp)")
    publish_tcp_force: bool = setting(True, help="read the controller's own TCP wrench estimate (getActualTCPForce) "
                                                 "every period and publish it as ArmWrench on force/arm (the "
                                                 "controller's last-resort force limit)")
    tcp_force_sign: float = setting(1.0, choices=(1.0, -1.0),
                                    help="+1: getActualTCPForce is the force the work exerts on the tool (pressing "
                                         "the tool down by hand raises ArmWrench.normal_force_n); -1: the opposite "
                                         "convention (docs/real-cell.md)")
    tcp_check_tolerance_m: float = setting(
        0.005, lo=0.0, hi=0.1,
        help="at start, warn if the robot's own TCP position differs from the URDF model's by more "
             "(0 = no check)")

    def __post_init__(self) -> None:
        _check_len("robot_ur.arm.payload_cog_m", self.payload_cog_m, 3)
        for name in ("dh_a_m", "dh_d_m", "dh_alpha_rad", "dh_theta_rad"):
            if getattr(self, name):
                _check_len(f"robot_ur.arm.{name}", getattr(self, name), 6)
        f = self.rtde_frequency_hz
        if f != 0.0 and f < 10.0:
            raise ConfigError(f"robot_ur.arm.rtde_frequency_hz = {f} must be 0 (detect) or in [10, 500] "
                              f"(125 on a CB3, 500 on an e-Series)")
        generation = ROBOT_KINEMATICS[self.robot_model].generation
        if f > NATIVE_RATE_HZ[generation]:
            raise ConfigError(f"robot_ur.arm.rtde_frequency_hz = {f}: robot_ur.arm.robot_model = "
                              f"{self.robot_model!r} is a {generation} arm, whose RTDE runs at "
                              f"{NATIVE_RATE_HZ[generation]:g} Hz at most")

    def kinematics(self) -> DhKinematics:
        """The arm's kinematics: ``robot_model``'s nominal DH parameters, with the calibrated ones
        of the ``dh_*`` fields in their place where given."""
        return arm_kinematics(self.robot_model, self.dh_a_m, self.dh_d_m, self.dh_alpha_rad, self.dh_theta_rad)


@dataclass(frozen=True)
class NetFtSettings:
    """The ATI NetFT / Axia F/T sensor over its RDT UDP protocol."""

    enabled: bool = setting(True, help="publish force/measured from the sensor")
    host: str = setting("", help="IP address of the sensor (backend = rtde)")
    port: int = setting(49152, lo=1, hi=65535, help="RDT UDP port (49152 on every NetFT/Axia)")
    counts_per_force: float = setting(1_000_000.0, lo=1.0, hi=1e9,
                                      help="from the sensor's web page (Axia80 default 1e6 per N)")
    counts_per_torque: float = setting(1_000_000.0, lo=1.0, hi=1e9,
                                       help="from the sensor's web page (Axia80 default 1e6 per N·m)")
    publish_rate_hz: float = setting(0.0, lo=0.0, hi=7000.0,
                                     help="Wrench messages per second, each the mean of the records "
                                          "since the last one; 0 = time.control_rate_hz")
    tare: str = setting("local", choices=TARE_MODES,
                        help="local: bias = mean of tare_samples records; device: the sensor's own "
                             "software bias command (0x42); none")
    tare_at_start: bool = setting(True, help="tare once at start (the tool must be out of contact)")
    tare_samples: int = setting(200, lo=1, hi=100_000)
    tare_timeout_s: float = setting(2.0, lo=0.1, hi=60.0)
    restart_after_silence_s: float = setting(0.5, lo=0.01, hi=60.0,
                                             help="re-send the start-streaming request after this silence")
    reject_status_errors: bool = setting(
        True, help="drop (and count) records whose status word has its error bit (31) set; other status "
                   "bits (e.g. 16, a latched monitor condition) are counted as warnings and the record is used")
    sensor_rpy_in_flange_rad: tuple[float, ...] = setting(
        (0.0, 0.0, 0.0), lo=-2 * math.pi, hi=2 * math.pi,
        help="orientation of the sensor frame in the flange frame (roll, pitch, yaw; Z-Y-X)")
    sensor_offset_in_flange_m: tuple[float, ...] = setting((0.0, 0.0, 0.0), lo=-0.5, hi=0.5,
                                                           help="sensor origin in the flange frame")
    tool_mass_kg: float = setting(0.8, lo=0.0, hi=10.0, help="mass the sensor carries (tool side)")
    tool_com_m: tuple[float, ...] = setting((0.0, 0.0, 0.06), lo=-0.5, hi=0.5,
                                            help="its centre of mass, sensor frame")
    gravity_m_s2: tuple[float, ...] = setting((0.0, 0.0, -9.80665), lo=-20.0, hi=20.0,
                                              help="gravity in the robot base (world) frame")
    socket_timeout_s: float = setting(0.05, lo=0.001, hi=5.0, help="longest blocking receive")

    def __post_init__(self) -> None:
        for name in ("sensor_rpy_in_flange_rad", "sensor_offset_in_flange_m", "tool_com_m", "gravity_m_s2"):
            _check_len(f"robot_ur.netft.{name}", getattr(self, name), 3)


@dataclass(frozen=True)
class FakeSettings:
    """The in-process fake cell of ``backend = "fake"`` (demos and tests): a kinematic arm, a
    spring contact against the workpiece's top, and a NetFT server on loopback fed by it."""

    rtde_frequency_hz: float = setting(125.0, lo=10.0, hi=500.0, help="the fake controller's rate")
    sensor_rate_hz: float = setting(500.0, lo=10.0, hi=7000.0, help="RDT records per second")
    contact_stiffness_n_m: float = setting(20000.0, lo=100.0, hi=1e7)
    contact_damping_n_s_m: float = setting(20.0, lo=0.0, hi=1e4)
    force_noise_n: float = setting(0.03, lo=0.0, hi=5.0)
    sensor_offset_n: tuple[float, ...] = setting(
        (0.4, -0.3, 1.5, 0.01, -0.02, 0.005), lo=-50.0, hi=50.0,
        help="constant bias of the fake sensor (fx fy fz tx ty tz): the tare must remove it")
    packet_loss: float = setting(0.0, lo=0.0, hi=0.9, help="probability that a record is lost")
    seed: int = setting(0, lo=0, hi=2**31 - 1)

    def __post_init__(self) -> None:
        _check_len("robot_ur.fake.sensor_offset_n", self.sensor_offset_n, 6)


@dataclass(frozen=True)
class RobotUrSettings:
    """The ``robot_ur`` section."""

    backend: str = setting("rtde", choices=BACKENDS,
                           help="rtde: the real arm (needs ur-rtde) and sensor; fake: the in-process fakes")
    arm: ArmSettings = section(ArmSettings)
    netft: NetFtSettings = section(NetFtSettings)
    fake: FakeSettings = section(FakeSettings)
    geometry: CellGeometry = section(CellGeometry)
    max_run_s: float = setting(0.0, lo=0.0, help="stop after this long (0: until stopped)")

    def check_backend(self) -> None:
        """Raise :class:`ConfigError` if the chosen backend lacks what it needs.

        Not a ``__post_init__`` check: the config loader builds the section's defaults (backend
        ``rtde``, no host) before the file's values are laid over them.
        """
        if self.backend == "rtde":
            if not self.arm.host:
                raise ConfigError("robot_ur.arm.host is required with robot_ur.backend = 'rtde' "
                                  "(the UR controller's IP address); use backend = 'fake' for the fakes")
            if self.netft.enabled and not self.netft.host:
                raise ConfigError("robot_ur.netft.host is required with robot_ur.backend = 'rtde' "
                                  "(the sensor's IP address), or set robot_ur.netft.enabled = false")


@dataclass(frozen=True)
class RobotUrConfig(RuntimeSettings):
    """Configuration of ``afrg robot-ur``. Real time only: a real arm has no lock-step."""

    robot_ur: RobotUrSettings = section(RobotUrSettings)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.time.mode != "realtime":
            raise ConfigError(
                f"time.mode = {self.time.mode!r}: robot_ur drives a real arm, which runs on its own clock "
                "and cannot wait for a lock-step command; set time.mode = \"realtime\" for every service "
                "of the cell (--set time.mode='\"realtime\"')")
