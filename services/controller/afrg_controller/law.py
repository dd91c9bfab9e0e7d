"""The hybrid force/position control law (Raibert & Craig), one control period at a time.

Along the selection ``S = n nᵀ`` (n = the surface normal) an admittance turns the force error
``e_F = F_target − F_feedback`` into a TCP velocity into the work; along ``I − S`` a PID tracks
the reference position (with the reference velocity as feed-forward); the orientation is held
by a proportional law on the rotation error. A damped-least-squares resolved-rate step maps the
TCP twist to joint velocities, which are then limited in speed and in change per period
(acceleration). Plain numpy + Pinocchio; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from .config import ControllerSettings
from .kinematics import rotation_error

#: What the normal axis does in a period.
NORMAL_POSITION, NORMAL_VELOCITY, NORMAL_FORCE = "position", "velocity", "force"


@dataclass
class LawOutput:
    """Joint velocity command and the TCP twist it was computed from (for telemetry/tests)."""

    dq_rad_s: np.ndarray
    tcp_velocity_m_s: np.ndarray
    saturated: bool


class HybridLaw:
    """Admittance along S, PID along I − S, resolved-rate with joint limits.

    Parameters
    ----------
    settings:
        The controller section (gains, limits).
    surface_normal:
        Unit vector n of the force-controlled direction (world); the tool presses along −n.
    control_period_s:
        The control period 1/f_c.
    """

    def __init__(self, settings: ControllerSettings, surface_normal: np.ndarray, control_period_s: float) -> None:
        n = np.asarray(surface_normal, dtype=float)
        self.normal = n / np.linalg.norm(n)
        self.press_direction = -self.normal
        self.selection = np.outer(self.normal, self.normal)
        self.tangent_projection = np.eye(3) - self.selection
        self.dt = float(control_period_s)
        s = settings
        self._n = self.normal.tolist()
        self._press = self.press_direction.tolist()
        self._mass = [float(x) for x in s.admittance_mass_kg]
        self._damping = [float(x) for x in s.admittance_damping_n_s_m]
        self._stiffness = [float(x) for x in s.admittance_stiffness_n_m]
        self.force_ki = s.force_integral_gain_m_n_s2
        self.force_integral_limit = s.force_integral_limit_m_s
        self.force_integral_band = s.force_integral_band_n
        self._kp = [float(x) for x in s.position_kp_1_s]
        self._ki = [float(x) for x in s.position_ki_1_s2]
        self._kd = [float(x) for x in s.position_kd]
        # anti-windup: each axis' integral contribution ki * ∫e stays within the limit
        self._integral_limits = [s.position_integral_limit_m_s / k if k > 0 else 0.0 for k in self._ki]
        self.orientation_kp = s.orientation_kp_1_s
        self._damping_matrix = np.eye(6) * s.dls_damping ** 2
        self.max_joint_speed = s.max_joint_speed_rad_s
        self.max_joint_step = s.max_joint_accel_rad_s2 * self.dt
        self.max_tcp_speed = s.max_tcp_speed_m_s
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget all integrators and the previous command (the arm is at rest)."""
        self.last_dq = np.zeros(6)
        self.position_integral = [0.0, 0.0, 0.0]
        self.last_position_error = None
        self.reset_force_control(0.0)

    def reset_force_control(self, initial_speed_into_work_m_s: float) -> None:
        """Start the admittance from the current descent speed, so the switch is smooth."""
        self.admittance_velocity = [d * float(initial_speed_into_work_m_s) for d in self._press]
        self.admittance_offset = [0.0, 0.0, 0.0]
        self.force_integral_speed = 0.0

    def hold_last(self) -> None:
        """Keep the integrators but treat the arm as commanded to rest (after a safe stop)."""
        self.last_dq = np.zeros(6)

    # ------------------------------------------------------------------ the law
    # The 3-vector parts run on Python floats: numpy's per-call overhead on length-3 arrays
    # costs more than the arithmetic (the whole step must stay well under a millisecond).

    def _along_normal(self, v: list[float]) -> list[float]:
        n = self._n
        dot = v[0] * n[0] + v[1] * n[1] + v[2] * n[2]
        return [dot * n[0], dot * n[1], dot * n[2]]

    def _along_tangent(self, v: list[float]) -> list[float]:
        a = self._along_normal(v)
        return [v[0] - a[0], v[1] - a[1], v[2] - a[2]]

    def admittance_step(self, force_error_n: float | None) -> list[float]:
        """Advance the admittance one period; return its TCP velocity (world, along S).

        ``None`` (no fresh feedback this period) stops the normal motion without integrating,
        so a stale value is never acted upon.
        """
        if force_error_n is None:
            self.admittance_velocity = [0.0, 0.0, 0.0]
            return self.admittance_velocity
        dt = self.dt
        e = float(force_error_n)
        vel = []
        for i in range(3):
            # semi-implicit Euler: the damping term is implicit, stable for any mass/damping
            m, d, k = self._mass[i], self._damping[i], self._stiffness[i]
            vel.append((m * self.admittance_velocity[i] + dt * (self._press[i] * e - k * self.admittance_offset[i]))
                       / (m + d * dt))
        vel = self._along_normal(vel)
        self.admittance_velocity = vel
        self.admittance_offset = [x + v * dt for x, v in zip(self.admittance_offset, vel)]
        if self.force_ki > 0.0 and abs(e) <= self.force_integral_band:
            lim = self.force_integral_limit
            self.force_integral_speed = min(max(self.force_integral_speed + self.force_ki * e * dt, -lim), lim)
        fi = self.force_integral_speed
        return [v + p * fi for v, p in zip(vel, self._press)]

    def position_step(self, position_error_m: list[float], tangent_only: bool) -> list[float]:
        """PID on the position error (on I − S only when ``tangent_only``)."""
        e = self._along_tangent(position_error_m) if tangent_only else list(position_error_m)
        dt = self.dt
        integral = [min(max(s + x * dt, -lim), lim)
                    for s, x, lim in zip(self.position_integral, e, self._integral_limits)]
        if tangent_only:
            integral = self._along_tangent(integral)
        self.position_integral = integral
        last = self.last_position_error
        self.last_position_error = e
        out = []
        for i in range(3):
            de = 0.0 if last is None else (e[i] - last[i]) / dt
            out.append(self._kp[i] * e[i] + self._ki[i] * integral[i] + self._kd[i] * de)
        return out

    def command(self, *, tcp_pos_m: np.ndarray, tcp_rot: np.ndarray, jacobian: np.ndarray,
                ref_pos_m: np.ndarray, ref_vel_m_s: np.ndarray, ref_rot: np.ndarray,
                normal_mode: str, force_error_n: float | None = None,
                normal_speed_m_s: float = 0.0) -> LawOutput:
        """One period of the law.

        Parameters
        ----------
        normal_mode:
            ``"force"`` (admittance on ``force_error_n``), ``"velocity"`` (move along n at
            ``normal_speed_m_s``, positive = away from the work) or ``"position"`` (PID on all
            three axes).
        """
        p, r, vr = tcp_pos_m.tolist(), ref_pos_m.tolist(), list(ref_vel_m_s)
        error = [r[0] - p[0], r[1] - p[1], r[2] - p[2]]
        if normal_mode == NORMAL_POSITION:
            pid = self.position_step(error, tangent_only=False)
            v = [a + b for a, b in zip(vr, pid)]
        else:
            pid = self.position_step(error, tangent_only=True)
            ff = self._along_tangent(vr)
            if normal_mode == NORMAL_FORCE:
                normal = self.admittance_step(force_error_n)
            elif normal_mode == NORMAL_VELOCITY:
                normal = [c * normal_speed_m_s for c in self._n]
            else:
                raise ValueError(f"unknown normal mode {normal_mode!r}")
            v = [a + b + c for a, b, c in zip(ff, pid, normal)]
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if speed > self.max_tcp_speed:
            v = [c * (self.max_tcp_speed / speed) for c in v]
        omega = self.orientation_kp * rotation_error(ref_rot, tcp_rot)
        twist = np.array((v[0], v[1], v[2], omega[0], omega[1], omega[2]))
        dq, saturated = self.resolve(jacobian, twist)
        return LawOutput(dq, twist[:3], saturated)

    def resolve(self, jacobian: np.ndarray, twist: np.ndarray) -> tuple[np.ndarray, bool]:
        """Damped least squares dq = Jᵀ (J Jᵀ + λ² I)⁻¹ twist, then speed and accel limits.

        Limits scale the whole vector (speed) or the whole change (acceleration), which keeps
        the direction of the TCP motion.
        """
        jjt = jacobian @ jacobian.T + self._damping_matrix
        # J Jᵀ + λ² I is symmetric positive definite: Cholesky (LAPACK posv) is exact and ~5x
        # cheaper than numpy's general solve on a 6x6
        _, y, info = lapack.dposv(jjt, twist)
        if info != 0:
            y = np.linalg.lstsq(jjt, twist, rcond=None)[0]
        dq = jacobian.T @ y
        saturated = False
        peak = max(map(abs, dq.tolist()))
        if peak > self.max_joint_speed:
            dq *= self.max_joint_speed / peak
            saturated = True
        change = dq - self.last_dq
        peak_change = max(map(abs, change.tolist()))
        if peak_change > self.max_joint_step:
            dq = self.last_dq + change * (self.max_joint_step / peak_change)
            saturated = True
        self.last_dq = dq
        return dq, saturated

    def brake(self) -> np.ndarray:
        """A command towards zero within the acceleration limit (used when no state is known)."""
        change = -self.last_dq
        peak = max(map(abs, change.tolist()))
        if peak > self.max_joint_step:
            change *= self.max_joint_step / peak
        self.last_dq = self.last_dq + change
        return self.last_dq.copy()
