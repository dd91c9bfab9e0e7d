"""The arm's kinematic model: TCP pose from joint angles, as the controller computes it.

Reuses :class:`afrg_controller.kinematics.TcpKinematics` (Pinocchio on the shared UR5 URDF,
TCP = :func:`afrg_shared.cell.tcp_in_flange`), so the pose in :class:`RobotState` is exactly
the one the controller's kinematics and robot_sim report. The URDF's root ``base_link`` is the
world frame; the UR controller's own ``base`` frame (in which ``getActualTCPPose`` is given)
is ``base_link`` turned by pi about z (ur_description's ``base_link-base_fixed_joint``).

One instance is not thread-safe (Pinocchio's data is shared): give each thread its own.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from afrg_controller.kinematics import TcpKinematics
from afrg_shared.cell import CellGeometry

#: Rotation world (URDF ``base_link``) <- UR controller ``base``.
UR_BASE_IN_WORLD = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])


class ArmModel:
    """TCP pose of the UR5 model at joint angles ``q``."""

    def __init__(self, geometry: CellGeometry) -> None:
        self.kin = TcpKinematics(geometry)

    def tcp(self, q_rad) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (m) and rotation world <- TCP (= world <- flange: same axes)."""
        return self.kin.tcp_pose(np.asarray(q_rad, dtype=float))

    @staticmethod
    def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
        q = pin.Quaternion(np.asarray(rotation, dtype=float))
        return np.array([q.w, q.x, q.y, q.z])

    def ur_base_pose(self, q_rad) -> list[float]:
        """The TCP pose as the UR controller reports it: ``[x, y, z, rx, ry, rz]`` in its base frame."""
        pos, rot = self.tcp(q_rad)
        r = UR_BASE_IN_WORLD.T
        return [*(r @ pos).tolist(), *pin.log3(r @ rot).tolist()]

    def tcp_mismatch_m(self, q_rad, ur_pose) -> float:
        """Distance between the model's TCP and the one the robot reports (``getActualTCPPose``)."""
        pos, _ = self.tcp(q_rad)
        reported = UR_BASE_IN_WORLD @ np.asarray(ur_pose, dtype=float)[:3]
        return float(np.linalg.norm(reported - pos))
