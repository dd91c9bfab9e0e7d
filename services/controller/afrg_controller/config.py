"""Typed configuration of the controller (``[controller]`` section of a cell config).

Gains are per-axis vectors in the world frame (x along the edge, y across it, z = the surface
normal), like ros2_controllers' admittance controller: every vector has a fixed length and
element bounds that are checked at load, so a bad file fails at start naming the field.
Only the entries along the selection S (the surface normal) of the admittance vectors and the
entries along I - S of the position PID vectors act in a force-controlled phase; outside force
control the normal axis is position controlled with the same PID.
"""

from __future__ import annotations

from dataclasses import dataclass

from afrg_shared.cell import CellGeometry
from afrg_shared.config import ConfigError, RuntimeSettings, section, setting
from afrg_shared.messages import FEEDBACK_SOURCES
from afrg_shared.ur5 import ROBOT_MODELS, DhKinematics, arm_kinematics


def _check_length(name: str, value: tuple, n: int) -> None:
    if len(value) != n:
        raise ConfigError(f"controller.{name} = {list(value)!r} must have {n} entries (x, y, z)")


@dataclass(frozen=True)
class ControllerSettings:
    """The ``controller`` section. Units are in the field names."""

    # --- force feedback
    feedback: str = setting("ft", choices=FEEDBACK_SOURCES,
                            help="acoustic (PSDRegNet estimate), baseline (peak tracker) or ft (wrench)")
    acoustic_estimator: str = setting("psdregnet", help="ForceEstimate.estimator name for feedback=acoustic")
    baseline_estimator: str = setting("baseline", help="ForceEstimate.estimator name for feedback=baseline")
    target_force_n: float = setting(3.0, lo=0.1, hi=7.0, help="target of a job that asks for 0 N (no target given)")
    contact_threshold_n: float = setting(0.5, lo=0.05, hi=5.0,
                                         help="feedback above this switches approach -> force control")
    # --- what the force loop holds under disc wear (docs/controller.md, "Regulation mode")
    regulate: str = setting("removal", choices=("removal", "force"),
                            help="removal: hold the acoustic estimate (the tool's load, so the removal rate); "
                                 "force: scale the acoustic/baseline feedback by mu_new / mu_predicted of the "
                                 "disc-life tracker (tool/disc) so the true normal force is held as the disc wears")
    regulate_max_scale: float = setting(1.6, lo=1.0, hi=3.0,
                                        help="regulate = force: the compensation mu_new / mu_predicted is "
                                             "clipped to [1 / this, this] (a wrong wear model cannot push hard)")
    # --- safety (cannot be changed by a job request)
    force_limit_n: float = setting(7.0, lo=0.5, hi=50.0, help="hard normal-force limit -> retract")
    force_trip_margin_n: float = setting(0.3, lo=0.0, hi=5.0,
                                         help="retract once the force exceeds limit - margin, so that "
                                              "the stopping distance keeps the true force below the limit")
    watchdog_periods: int = setting(2, lo=1, hi=50,
                                    help="feedback or robot state older than this many periods -> retract")
    realtime_watchdog_periods: int = setting(4, lo=1, hi=100,
                                             help="the same in real-time mode, where arrival jitters")
    feedback_wait_s: float = setting(2.0, lo=0.0, hi=10.0,
                                     help="lock-step: how long to wait for a tick's feedback before "
                                          "answering with the stale one (below time.lockstep_timeout_s, "
                                          "so the simulator does not give up on the command first)")
    # --- safety channels independent of the F/T sensor (docs/controller.md, "Safety")
    arm_force_limit_n: float = setting(15.0, lo=1.0, hi=500.0,
                                       help="the arm's own TCP force estimate (ArmWrench on force/arm, biased at "
                                            "each pass start) above this -> retract, whatever the audio says")
    arm_disagreement_n: float = setting(4.0, lo=0.0, hi=500.0,
                                        help="approach, contact, grind: the arm's force estimate above the feedback "
                                             "by more than this -> retract (the feedback does not see the load: a "
                                             "speed-controlled tool, a wrong model); 0 = off")
    stall_speed_ratio: float = setting(0.45, lo=0.0, hi=0.99,
                                       help="the tool's rotation (the PSD's dominant peak) below this share of its "
                                            "free speed -> retract (overload, on the way to the stall); 0 = off")
    tool_free_speed_hz: float = setting(577.6, lo=1.0, hi=1e5,
                                        help="the tool's free speed for stall_speed_ratio when no measured one "
                                             "(tool/free_speed, not applied to the frames) has arrived")
    stall_min_peak_to_floor: float = setting(5.0, lo=1.0, hi=1e6,
                                             help="the stall check judges only frames whose peak is at least this "
                                                  "many times their median (a silent or noise-only frame has no "
                                                  "rotation line to read)")
    clip_trip_fraction: float = setting(0.001, lo=0.0, hi=1.0,
                                        help="acoustic/baseline feedback, approach to grind: a PSD frame whose audio "
                                             "has more than this share of samples at full scale -> retract; 1 = off")
    max_depth_m: float = setting(0.003, lo=0.0, hi=0.05,
                                 help="TCP may not go deeper than this below the unground top")
    workspace_edge_margin_m: float = setting(0.03, lo=0.0, hi=0.5, help="x margin beyond the edge ends")
    workspace_lateral_m: float = setting(0.03, lo=0.001, hi=0.5, help="max |y - edge y| of the TCP")
    workspace_height_m: float = setting(0.15, lo=0.01, hi=1.0, help="max TCP height above the top")
    joint_limit_margin_rad: float = setting(0.1, lo=0.0, hi=1.0)
    max_joint_speed_rad_s: float = setting(1.0, lo=0.01, hi=3.14)
    max_joint_accel_rad_s2: float = setting(8.0, lo=0.1, hi=100.0)
    max_tcp_speed_m_s: float = setting(0.1, lo=0.001, hi=1.0)
    # --- admittance along S: M dv/dt + D v + K x = e_F  (v = velocity into the work)
    admittance_mass_kg: tuple[float, ...] = setting((10.0, 10.0, 10.0), lo=0.01, hi=1e4)
    admittance_damping_n_s_m: tuple[float, ...] = setting((2500.0, 2500.0, 2500.0), lo=1.0, hi=1e6)
    admittance_stiffness_n_m: tuple[float, ...] = setting((0.0, 0.0, 0.0), lo=0.0, hi=1e6)
    force_integral_gain_m_n_s2: float = setting(4e-4, lo=0.0, hi=1.0,
                                                help="integral of the force error added to v "
                                                     "(removes the error a receding surface causes)")
    force_integral_limit_m_s: float = setting(0.002, lo=0.0, hi=0.05)
    force_integral_band_n: float = setting(0.3, lo=0.0, hi=10.0,
                                           help="integrate only while |force error| is below this "
                                                "(no wind-up during the rise)")
    # --- position PID along I - S (and along S outside force control)
    position_kp_1_s: tuple[float, ...] = setting((8.0, 8.0, 8.0), lo=0.0, hi=200.0)
    position_ki_1_s2: tuple[float, ...] = setting((2.0, 2.0, 0.0), lo=0.0, hi=1000.0)
    position_kd: tuple[float, ...] = setting((0.0, 0.0, 0.0), lo=0.0, hi=10.0)
    position_integral_limit_m_s: float = setting(0.005, lo=0.0, hi=0.1)
    orientation_kp_1_s: float = setting(5.0, lo=0.0, hi=200.0)
    dls_damping: float = setting(0.02, lo=1e-4, hi=1.0, help="lambda of the damped least squares")
    # --- motion of the phases
    safe_height_m: float = setting(0.02, lo=0.002, hi=0.2, help="TCP height above the top for transit")
    transit_speed_m_s: float = setting(0.03, lo=0.001, hi=0.2)
    approach_speed_m_s: float = setting(0.003, lo=0.0002, hi=0.02, help="descent speed near the top")
    approach_fast_speed_m_s: float = setting(0.015, lo=0.0005, hi=0.1, help="descent speed far above")
    approach_slow_distance_m: float = setting(0.002, lo=0.0, hi=0.05,
                                              help="slow down this far above the top; contact is only "
                                                   "accepted below this height (a noisy estimate cannot "
                                                   "fake a contact in the air)")
    ft_bias_window_s: float = setting(0.05, lo=0.0, hi=2.0,
                                      help="the F/T bias at each pass start is the mean of the readings "
                                           "over this window (0: the latest reading)")
    contact_confirm_periods: int = setting(2, lo=1, hi=50,
                                           help="consecutive feedback samples above the threshold")
    retract_speed_m_s: float = setting(0.02, lo=0.001, hi=0.2)
    settle_band_n: float = setting(0.15, lo=0.01, hi=2.0,
                                   help="contact -> grind once |target - feedback| is within this")
    contact_settle_max_s: float = setting(2.0, lo=0.0, hi=30.0)
    default_point_m: float = setting(0.005, lo=0.0, hi=1.0, help="fixed-point / line start if none given")
    # --- job metrics
    metrics_settle_s: float = setting(1.0, lo=0.0, hi=60.0,
                                      help="steady-state window starts this long after contact")
    progress_period_s: float = setting(0.5, lo=0.01, hi=60.0, help="progress events, simulated seconds")
    max_job_duration_s: float = setting(3600.0, lo=1.0, hi=1e5)
    # --- the arm: the same values as robot_ur.arm's (afrg_shared.ur5.arm_kinematics)
    robot_model: str = setting("ur5", choices=ROBOT_MODELS,
                               help="the arm's kinematics: ur5 (CB3, the simulator's) or ur5e (e-Series); "
                                    "= robot_ur.arm.robot_model")
    dh_a_m: tuple[float, ...] = setting((), lo=-2.0, hi=2.0, help="calibrated DH a1..a6 (m); = robot_ur.arm.dh_a_m")
    dh_d_m: tuple[float, ...] = setting((), lo=-2.0, hi=2.0, help="calibrated DH d1..d6 (m); = robot_ur.arm.dh_d_m")
    dh_alpha_rad: tuple[float, ...] = setting((), lo=-3.1416, hi=3.1416,
                                              help="calibrated DH alpha1..alpha6; = robot_ur.arm.dh_alpha_rad")
    dh_theta_rad: tuple[float, ...] = setting((), lo=-3.1416, hi=3.1416,
                                              help="calibrated joint offsets; = robot_ur.arm.dh_theta_rad")
    kinematics_check_tolerance_m: float = setting(
        0.005, lo=0.0, hi=0.1,
        help="refuse every job when the TCP position the robot reports differs from this arm's forward "
             "kinematics by more (a robot_model or DH mismatch with robot_ur / robot_sim; 0 = no check)")
    geometry: CellGeometry = section(CellGeometry)

    def __post_init__(self) -> None:
        for name in ("admittance_mass_kg", "admittance_damping_n_s_m", "admittance_stiffness_n_m",
                     "position_kp_1_s", "position_ki_1_s2", "position_kd"):
            _check_length(name, getattr(self, name), 3)
        if self.contact_threshold_n >= self.force_limit_n - self.force_trip_margin_n:
            raise ConfigError(f"controller.contact_threshold_n = {self.contact_threshold_n} must be "
                              f"below controller.force_limit_n - force_trip_margin_n = "
                              f"{self.force_limit_n - self.force_trip_margin_n}")
        for name in ("dh_a_m", "dh_d_m", "dh_alpha_rad", "dh_theta_rad"):
            if getattr(self, name) and len(getattr(self, name)) != 6:
                raise ConfigError(f"controller.{name} = {list(getattr(self, name))!r} must have 6 entries")
        if self.default_point_m > self.geometry.workpiece_length_m:
            raise ConfigError(f"controller.default_point_m = {self.default_point_m} lies beyond the "
                              f"edge (length {self.geometry.workpiece_length_m} m)")

    def kinematics(self) -> DhKinematics:
        """The arm: ``robot_model``'s nominal DH parameters with the ``dh_*`` values in their place."""
        return arm_kinematics(self.robot_model, self.dh_a_m, self.dh_d_m, self.dh_alpha_rad, self.dh_theta_rad)

    @property
    def feedback_estimator(self) -> str | None:
        """ForceEstimate.estimator name the feedback must carry (None for ft)."""
        return {"acoustic": self.acoustic_estimator, "baseline": self.baseline_estimator}.get(self.feedback)


@dataclass(frozen=True)
class ControllerConfig(RuntimeSettings):
    """Configuration of ``afrg controller``."""

    controller: ControllerSettings = section(ControllerSettings)
