"""The arm's own TCP wrench estimate, from simulated joint torques (no Zenoh).

A UR computes its TCP force (``getActualTCPForce``) from the motor currents: the torque each
joint needs beyond what its model of gravity, inertia and friction predicts, mapped to the TCP
through the Jacobian. That estimate is coarse, and this model makes it coarse the same way, in
joint space (docs/robot_sim.md, "The arm's wrench estimate"):

    tau_hat = J_p^T f + b + e_fric * tanh(dq / dq_fric) + n,   n ~ N(0, sigma^2) white per sample
    tau_f   = first-order low-pass of tau_hat (time constant filter_time_constant_s)
    w_hat   = J^-T tau_f          (6-vector: force at the TCP, moment about it; base frame)

with ``f`` the contact force the work exerts on the tool (the period's mean, as the arm's servos
feel it), ``b`` a constant per-joint bias drawn from the seed (the current-to-torque and gravity
model errors of one arm) and ``e_fric`` a friction-compensation error that flips with each
joint's direction of motion. The joint figures map to several newtons at the TCP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afrg_shared.config import ConfigError, setting


def _six(name: str, values) -> None:
    if len(values) != 6:
        raise ConfigError(f"arm_wrench.{name} must have 6 entries (one per joint), got {len(values)}")


@dataclass(frozen=True)
class ArmWrenchSettings:
    """Scenario section ``[arm_wrench]``: the arm's current-based TCP wrench estimate."""

    enabled: bool = setting(True, help="publish the arm's TCP wrench estimate (ArmWrench on force/arm)")
    joint_torque_noise_nm: list[float] = setting(default_factory=lambda: [0.5, 0.5, 0.3, 0.15, 0.15, 0.15],
                                                 lo=0.0, hi=20.0,
                                                 help="white noise per joint and sample, 1 sigma, before the filter")
    joint_torque_bias_nm: list[float] = setting(default_factory=lambda: [2.0, 2.0, 1.2, 0.6, 0.6, 0.6],
                                                lo=0.0, hi=50.0,
                                                help="constant bias per joint, 1 sigma (drawn once from the seed)")
    joint_friction_error_nm: list[float] = setting(default_factory=lambda: [0.15, 0.15, 0.1, 0.05, 0.05, 0.05],
                                                   lo=0.0, hi=20.0,
                                                   help="friction-compensation error per joint, with the sign of "
                                                        "its speed")
    friction_speed_rad_s: float = setting(0.02, lo=1e-4, hi=1.0, help="joint speed over which the friction error "
                                                                      "turns with the direction (tanh width)")
    filter_time_constant_s: float = setting(0.05, lo=0.0, hi=2.0, help="first-order low-pass of the estimate")

    def __post_init__(self) -> None:
        for name in ("joint_torque_noise_nm", "joint_torque_bias_nm", "joint_friction_error_nm"):
            _six(name, getattr(self, name))


class ArmWrenchModel:
    """One arm's estimate: ``step(jacobian, force_world, dq, dt) -> (force3, torque3)``."""

    def __init__(self, settings: ArmWrenchSettings, rng: np.random.Generator) -> None:
        self.settings = settings
        self._rng = rng
        self._noise = np.asarray(settings.joint_torque_noise_nm, dtype=float)
        self._friction = np.asarray(settings.joint_friction_error_nm, dtype=float)
        self.bias_nm = rng.standard_normal(6) * np.asarray(settings.joint_torque_bias_nm, dtype=float)
        self._filtered: np.ndarray | None = None

    def step(self, jacobian: np.ndarray, force_world, dq_rad_s, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = self.settings
        tau = self.bias_nm + self._friction * np.tanh(np.asarray(dq_rad_s, dtype=float) / s.friction_speed_rad_s)
        tau = tau + self._noise * self._rng.standard_normal(6)
        if force_world is not None:
            tau = tau + jacobian[:3].T @ np.asarray(force_world, dtype=float)
        if self._filtered is None or s.filter_time_constant_s <= 0.0:
            self._filtered = tau
        else:
            alpha = dt_s / (s.filter_time_constant_s + dt_s)
            self._filtered = self._filtered + alpha * (tau - self._filtered)
        try:
            wrench = np.linalg.solve(jacobian.T, self._filtered)
        except np.linalg.LinAlgError:  # a singular pose: the controller cannot map it either
            wrench = np.full(6, math.nan)
        return wrench[:3], wrench[3:]


__all__ = ["ArmWrenchModel", "ArmWrenchSettings"]
