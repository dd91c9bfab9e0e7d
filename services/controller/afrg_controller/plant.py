"""A light stand-in for the simulated cell: kinematic UR5 + spring contact against the edge.

Used by the controller's tests and benchmark when the MuJoCo simulator is not needed. It has
the ``reset()`` / ``step(dq)`` interface of :class:`afrg_robot_sim.cell.SimulatedCell` and
returns observations with ``robot_state`` and ``wrench`` messages and a small ``truth``. Physics
is deliberately simple: joints follow the commanded velocity through a first-order servo lag;
the normal force is a spring-damper on the penetration of the TCP into the current surface;
material is removed at a rate proportional to the force (Preston), spread over the disc
thickness, so the surface recedes and the controller must feed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from afrg_shared.cell import HOME_Q_RAD, CellGeometry
from afrg_shared.messages import RobotState, Wrench

from .kinematics import TcpKinematics


@dataclass
class PlantTruth:
    fn_true_n: float
    in_contact: bool
    depth_x0_m: float
    depth_dx_m: float
    depth_mm: np.ndarray


@dataclass
class PlantObservation:
    tick: int
    t: float
    robot_state: RobotState
    wrench: Wrench
    truth: PlantTruth


class SpringContactPlant:
    """Kinematic arm + compliant contact (see module docstring)."""

    def __init__(self, geometry: CellGeometry | None = None, control_rate_hz: float = 100.0, *,
                 contact_stiffness_n_m: float = 20_000.0, contact_damping_n_s_m: float = 20.0,
                 ft_noise_n: float = 0.05, removal_m_per_n_s: float = 1e-5, servo_tau_s: float = 0.008,
                 substeps: int = 10, seed: int = 0) -> None:
        self.geometry = geometry or CellGeometry()
        self.kin = TcpKinematics(self.geometry)
        self.f_c = control_rate_hz
        self.k = contact_stiffness_n_m
        self.c = contact_damping_n_s_m
        self.noise = ft_noise_n
        self.removal = removal_m_per_n_s
        self.tau = servo_tau_s
        self.substeps = substeps
        self.seed = seed
        g = self.geometry
        self.dx = g.depth_resolution_m
        self.depth_m = np.zeros(int(round(g.workpiece_length_m / self.dx)) + 1)
        self.reset()

    def reset(self) -> PlantObservation:
        self.rng = np.random.default_rng(self.seed)
        self.q = np.array(HOME_Q_RAD, dtype=float)
        self.dq = np.zeros(6)
        self.tick = 0
        self.depth_m[:] = 0.0
        self.fn = 0.0
        self._last_pen = 0.0
        return self._observe()

    def _contact_slice(self, x_world: float) -> slice:
        g = self.geometry
        half = 0.5 * g.disc_thickness_m
        lo = int(np.floor((x_world - half - g.workpiece_start_x_m) / self.dx))
        hi = int(np.ceil((x_world + half - g.workpiece_start_x_m) / self.dx)) + 1
        lo, hi = max(lo, 0), min(hi, self.depth_m.size)
        return slice(lo, hi)

    def step(self, dq_cmd_rad_s) -> PlantObservation:
        dq_cmd = np.asarray(dq_cmd_rad_s, dtype=float)
        h = 1.0 / (self.f_c * self.substeps)
        alpha = h / (self.tau + h) if self.tau > 0 else 1.0
        g = self.geometry
        for _ in range(self.substeps):
            self.dq += alpha * (dq_cmd - self.dq)
            self.q += self.dq * h
            pos, _ = self.kin.tcp_pose(self.q)
            sl = self._contact_slice(pos[0])
            if sl.start < sl.stop:
                surface = g.workpiece_top_z_m - float(self.depth_m[sl].max())
                pen = surface - pos[2]
            else:
                pen = 0.0
            rate = (pen - self._last_pen) / h
            self._last_pen = pen
            self.fn = max(0.0, self.k * pen + self.c * rate) if pen > 0.0 else 0.0
            if self.fn > 0.0 and sl.start < sl.stop:
                # Preston: removal rate ∝ force; the cut levels the contact slice to a new bottom
                cut_depth = (g.workpiece_top_z_m - surface) + self.removal * self.fn * h
                self.depth_m[sl] = np.maximum(self.depth_m[sl], cut_depth)
        self.tick += 1
        return self._observe()

    def _observe(self) -> PlantObservation:
        t = self.tick / self.f_c
        pos, rot = self.kin.tcp_pose(self.q)
        quat = pin.Quaternion(rot)
        state = RobotState(seq=self.tick, t=t, tick=self.tick, q_rad=self.q.copy(), dq_rad_s=self.dq.copy(),
                           tcp_pos_m=pos, tcp_quat_wxyz=np.array([quat.w, quat.x, quat.y, quat.z]))
        measured = self.fn + self.noise * float(self.rng.standard_normal())
        wrench = Wrench(seq=self.tick, t=t, tick=self.tick, force_n=np.array([0.0, 0.0, measured]),
                        torque_nm=np.zeros(3), normal_force_n=measured)
        truth = PlantTruth(self.fn, self.fn > 0.0, 0.0, self.dx, (self.depth_m * 1e3).astype(np.float32))
        return PlantObservation(self.tick, t, state, wrench, truth)
