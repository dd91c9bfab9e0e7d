"""The scenario of one simulated grinding run: a TOML file of physical facts, not code.

A scenario names the workpiece material, the disc's state, the acoustic conditions and the
seed; every other physical parameter has a calibrated default (see docs/robot_sim.md for the
values and why they were chosen) and may be overridden in its section::

    material = "sus304"
    disc_sharpness = 1.0
    ambient_noise_db = 85.0
    mic_gain_db = -6.0
    seed = 7

    [tool]
    stall_torque_nm = 0.07

    [materials.sus304]
    specific_energy_j_mm3 = 400.0

The top-level ``ambient_noise_db`` and ``mic_gain_db`` are the ones to set: they are copied into
the ``[microphone]`` section, overriding whatever it says.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Mapping

from afrg_shared.cell import CellGeometry
from afrg_shared.config import ConfigError, load_config, section, setting
from afrg_shared.ur5 import MAX_JOINT_SPEED_RAD_S

from .arm_wrench import ArmWrenchSettings
from .effects import EffectsSettings
from .faults import FaultSettings
from .ft_sensor import FtSensorSettings
from .sound import MicrophoneSettings
from .units import UnitSpread

MATERIALS = ("aa6061", "sus304")
#: Named factory ambient profiles (sound.py draws each one's sources per profile and seed).
FACTORY_PROFILES = ("quiet", "workshop", "factory", "heavy")
#: Largest unit index (any index below it is a valid, drawn unit).
MAX_UNIT_INDEX = 2**31 - 1


@dataclass(frozen=True)
class ToolSettings:
    """Rotary tool (Dremel 200-like, 125 W universal motor) and its disc drive train."""

    no_load_speed_rad_s: float = setting(3665.0, lo=100.0, hi=10000.0,
                                         help="omega_0 of the linear motor curve (35,000 rpm)")
    stall_torque_nm: float = setting(0.07, lo=1e-3, hi=1.0, help="tau_s of the linear motor curve")
    rotor_inertia_kg_m2: float = setting(3e-6, lo=1e-7, hi=1e-3, help="rotor + collet + disc J")
    coulomb_friction_nm: float = setting(3e-4, lo=0.0, hi=0.05, help="bearing/brush friction")
    viscous_friction_nm_s_rad: float = setting(1e-7, lo=0.0, hi=1e-4, help="windage, per rad/s")
    ripple_fraction: float = setting(0.05, lo=0.0, hi=0.5,
                                     help="torque ripple amplitude as a fraction of motor torque")
    ripple_frequency_hz: float = setting(100.0, lo=0.0, hi=1000.0, help="twice the mains frequency")
    running_at_start: bool = setting(True, help="the tool spins at its no-load speed at reset")
    # electronic speed control (scenario key speed_control): a regulator holds the set speed
    # with a small droop, up to what the motor can give at full (boosted) voltage
    regulated_droop: float = setting(0.015, lo=0.001, hi=0.2,
                                     help="speed-controlled tool: speed drop at the torque limit")
    regulated_voltage_headroom: float = setting(1.5, lo=1.0, hi=2.0,
                                                help="speed-controlled tool: full-drive voltage / nominal")
    # winding heating (effects.motor_heating)
    ambient_temperature_c: float = setting(25.0, lo=-20.0, hi=60.0, help="air and tool at start")
    thermal_time_constant_s: float = setting(240.0, lo=10.0, hi=3600.0,
                                             help="winding temperature time constant")
    thermal_resistance_k_w: float = setting(0.8, lo=0.05, hi=10.0, help="winding to air, K per W of loss")
    stall_loss_w: float = setting(90.0, lo=0.0, hi=500.0, help="electrical loss at stall (copper)")
    idle_loss_w: float = setting(12.0, lo=0.0, hi=200.0, help="loss at no load (iron, brushes)")
    copper_coefficient_per_k: float = setting(0.0039, lo=0.0, hi=0.01, help="copper resistance +0.39 %/K")
    copper_share: float = setting(0.2, lo=0.0, hi=1.0,
                                  help="share of the stall current limit set by the winding resistance")


@dataclass(frozen=True)
class SupplySettings:
    """Mains supply of the tool: slow drift and short sags around ``supply_voltage_ratio``."""

    drift_per_10min: float = setting(0.01, lo=0.0, hi=0.1,
                                     help="random-walk 1 sigma of V/V_nom over 10 minutes")
    drift_limit: float = setting(0.03, lo=0.0, hi=0.2, help="the drift stays within this of nominal")
    sag_rate_per_min: float = setting(0.5, lo=0.0, hi=60.0, help="mean rate of sags")
    sag_depth_min: float = setting(0.05, lo=0.0, hi=0.5)
    sag_depth_max: float = setting(0.15, lo=0.0, hi=0.5)
    sag_duration_min_s: float = setting(0.1, lo=0.001, hi=10.0)
    sag_duration_max_s: float = setting(1.0, lo=0.001, hi=10.0)


@dataclass(frozen=True)
class AudioClockSettings:
    """The audio interface's clock against the robot's (effects.clock_offset), per mic mount
    (the mount's audio chain): a fixed offset (input latency the stamps do not know) and a
    rate error (skew) of the ADC's crystal."""

    max_offset_s: float = setting(0.02, lo=0.0, hi=0.5, help="offsets are drawn uniformly in [0, this]")
    skew_sigma_ppm: float = setting(25.0, lo=0.0, hi=1000.0, help="sample-rate error, 1 sigma")
    skew_limit_ppm: float = setting(50.0, lo=0.0, hi=1000.0, help="largest sample-rate error")


@dataclass(frozen=True)
class ContactSettings:
    """Compliant contact of the disc periphery with the current surface of the edge."""

    stiffness_n_m: float = setting(20000.0, lo=1000.0, hi=1e6,
                                   help="tool/bracket stiffness k_c (20 N/mm)")
    damping_s_m: float = setting(5.0, lo=0.0, hi=1000.0,
                                 help="Hunt-Crossley damping: F = k d (1 + damping * d')")
    process_substep_s: float = setting(0.005, lo=1e-5, hi=0.01,
                                       help="largest step of the tool/contact/removal dynamics")


@dataclass(frozen=True)
class MaterialSettings:
    """Grinding behaviour of the disc on one workpiece material."""

    specific_energy_j_mm3: float = setting(280.0, lo=1.0, hi=1e5,
                                           help="u: friction work per removed volume")
    mu_sharp: float = setting(0.45, lo=0.01, hi=2.0, help="F_t/F_n of a new disc")
    mu_worn: float = setting(0.25, lo=0.01, hi=2.0, help="F_t/F_n of a fully worn disc")
    wear_work_j: float = setting(5e5, lo=1.0, hi=1e12,
                                 help="friction work that lowers sharpness by a factor e")
    # Malkin's partition (effects.energy_partition, glazing): u = u_chip + u_plough + u_slide;
    # with the partition off, u = specific_energy_j_mm3
    chip_energy_j_mm3: float = setting(60.0, lo=0.0, hi=1e5, help="u_chip: energy of chip formation")
    plough_force_ref_n: float = setting(4.0, lo=0.1, hi=100.0,
                                        help="normal force at which u_chip + u_plough = specific_energy_j_mm3")
    plough_exponent: float = setting(0.5, lo=0.0, hi=2.0,
                                     help="size effect: u_plough ~ (F_ref / F_n)^this")
    plough_force_floor_n: float = setting(0.5, lo=0.01, hi=10.0, help="u_plough stops rising below this force")
    slide_energy_j_mm3: float = setting(150.0, lo=0.0, hi=1e5, help="u_slide at full wear-flat fraction")
    glazing_work_j: float = setting(1e7, lo=1.0, hi=1e13,
                                    help="friction work over which the wear-flat fraction tends to 1 - 1/e")
    # break-in (effects.break_in)
    break_in_mu_gain: float = setting(0.12, lo=0.0, hi=1.0, help="extra mu of a new disc's protruding grits")
    break_in_energy_drop: float = setting(0.2, lo=0.0, hi=0.9, help="relative drop of u on a new disc")
    break_in_work_j: float = setting(400.0, lo=1.0, hi=1e6, help="friction work over which break-in decays by e")
    # radius shrink (effects.radius_shrink)
    grinding_ratio: float = setting(8.0, lo=0.1, hi=1000.0, help="G: workpiece volume / disc volume lost")
    # clogging (effects.clogging)
    loading_volume_mm3: float = setting(0.0, lo=0.0, hi=1e6,
                                        help="removed volume that loads the disc by 1 - 1/e (0: no clogging)")
    loading_mu_drop: float = setting(0.25, lo=0.0, hi=0.9, help="relative mu drop of a fully loaded disc")
    loading_energy_rise: float = setting(0.4, lo=0.0, hi=5.0, help="relative u rise of a fully loaded disc")
    shed_interval_mm3: float = setting(8.0, lo=0.01, hi=1e6, help="mean removed volume between sheddings")
    shed_fraction_min: float = setting(0.3, lo=0.0, hi=1.0, help="smallest share of the load shed at once")
    shed_fraction_max: float = setting(0.8, lo=0.0, hi=1.0)

    def __post_init__(self) -> None:
        if self.mu_worn > self.mu_sharp:
            raise ConfigError(f"mu_worn = {self.mu_worn} must not exceed mu_sharp = {self.mu_sharp}")


def _aa6061() -> MaterialSettings:
    # Soft, ductile: the disc barely dulls but loads with adhered chips (docs/robot_sim.md).
    return MaterialSettings(specific_energy_j_mm3=280.0, mu_sharp=0.45, mu_worn=0.25, wear_work_j=5e5,
                            chip_energy_j_mm3=40.0, slide_energy_j_mm3=100.0, glazing_work_j=2e6,
                            grinding_ratio=15.0, loading_volume_mm3=60.0)


def _sus304() -> MaterialSettings:
    # Harder, work-hardening steel: more energy per volume and the disc dulls ~100x faster
    # (docs/robot_sim.md: the wear calibration).
    return MaterialSettings(specific_energy_j_mm3=320.0, mu_sharp=0.55, mu_worn=0.3, wear_work_j=4000.0,
                            chip_energy_j_mm3=60.0, slide_energy_j_mm3=150.0, glazing_work_j=8000.0,
                            grinding_ratio=5.0, loading_volume_mm3=0.0)


@dataclass(frozen=True)
class Materials:
    aa6061: MaterialSettings = section(_aa6061)
    sus304: MaterialSettings = section(_sus304)


@dataclass(frozen=True)
class ArmSettings:
    """UR5 joint servos: an integrated velocity reference tracked by a PD loop with velocity
    feed-forward (like speedj), reflected gear inertia, speed and position limits."""

    servo_bandwidth_hz: float = setting(15.0, lo=1.0, hi=60.0)
    servo_damping_ratio: float = setting(1.0, lo=0.1, hi=5.0)
    armature_kg_m2: list[float] = setting(default_factory=lambda: [1.0, 1.0, 0.6, 0.2, 0.2, 0.2],
                                          lo=1e-3, hi=100.0, help="reflected rotor inertia per joint")
    max_joint_speed_rad_s: float = setting(MAX_JOINT_SPEED_RAD_S, lo=0.01, hi=2 * math.pi)
    physics_timestep_s: float = setting(0.002, lo=1e-4, hi=0.005, help="largest MuJoCo step")
    apply_contact_force: bool = setting(True, help="the contact wrench loads the arm's servos")

    def __post_init__(self) -> None:
        if len(self.armature_kg_m2) != 6:
            raise ConfigError(f"arm.armature_kg_m2 must have 6 entries, got {len(self.armature_kg_m2)}")


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a simulated run; same scenario and commands give the same run."""

    material: str = setting("aa6061", choices=MATERIALS)
    disc_sharpness: float = setting(1.0, lo=0.0, hi=1.0, help="1 = new disc, 0 = fully worn")
    ambient_noise_db: float = setting(85.0, lo=0.0, hi=130.0,
                                      help="factory ambient level, dB(A); 0 turns ambient off")
    mic_gain_db: float = setting(0.0, lo=-60.0, hi=60.0, help="uncalibrated mic placement gain")
    seed: int = setting(0, lo=0, hi=2**63 - 1, help="noise only: the units do not depend on it")
    supply_voltage_ratio: float = setting(1.0, lo=0.80, hi=1.15, help="mains voltage / nominal")
    tool_unit: int = setting(0, lo=0, hi=MAX_UNIT_INDEX, help="which rotary tool (a drawn unit)")
    disc_unit: int = setting(0, lo=0, hi=MAX_UNIT_INDEX, help="which cut-off disc (a drawn unit)")
    mic_mount: int = setting(0, lo=0, hi=MAX_UNIT_INDEX, help="which microphone mounting (a drawn unit)")
    factory: str = setting("factory", choices=FACTORY_PROFILES, help="ambient profile")
    speed_control: bool = setting(False, help="an electronically speed-regulated tool")
    geometry: CellGeometry = section(CellGeometry)
    # the realistic cell is built and tested but not yet the default: with it, the acoustic
    # closed loop on a model trained on one setup fails the system tests (a second job reads
    # contact in the air); `[effects] enabled = true` turns every effect on (docs/robot_sim.md)
    effects: EffectsSettings = section(EffectsSettings.none)
    units: UnitSpread = section(UnitSpread)
    supply: SupplySettings = section(SupplySettings)
    tool: ToolSettings = section(ToolSettings)
    contact: ContactSettings = section(ContactSettings)
    materials: Materials = section(Materials)
    ft_sensor: FtSensorSettings = section(FtSensorSettings)
    arm: ArmSettings = section(ArmSettings)
    microphone: MicrophoneSettings = section(MicrophoneSettings)
    audio_clock: AudioClockSettings = section(AudioClockSettings)
    arm_wrench: ArmWrenchSettings = section(ArmWrenchSettings)
    faults: FaultSettings = section(FaultSettings)

    def __post_init__(self) -> None:
        if self.material not in MATERIALS:
            raise ConfigError(f"material = {self.material!r} is not one of {list(MATERIALS)}")
        if self.factory not in FACTORY_PROFILES:
            raise ConfigError(f"factory = {self.factory!r} is not one of {list(FACTORY_PROFILES)}")
        mic = self.microphone
        if (getattr(mic, "ambient_noise_db", None), getattr(mic, "mic_gain_db", None)) != \
                (self.ambient_noise_db, self.mic_gain_db):
            object.__setattr__(self, "microphone", dataclasses.replace(
                mic, ambient_noise_db=self.ambient_noise_db, mic_gain_db=self.mic_gain_db))

    @property
    def material_settings(self) -> MaterialSettings:
        """The grinding parameters of this scenario's material."""
        return getattr(self.materials, self.material)


def load_scenario(path: str | os.PathLike | None = None, *, data: Mapping[str, Any] | None = None,
                  overrides: tuple[str, ...] | list[str] = ()) -> Scenario:
    """Read and validate a scenario TOML file (or ``data``); ``overrides`` are ``a.b=value``.

    Raises :class:`afrg_shared.config.ConfigError` naming the bad field.
    """
    return load_config(Scenario, file=path, data=data, overrides=overrides, env={})
