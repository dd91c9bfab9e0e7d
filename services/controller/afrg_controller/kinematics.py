"""UR5 kinematics at the TCP (the disc's contact point), from the shared URDF with Pinocchio."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from afrg_shared.cell import CellGeometry, tcp_in_flange
from afrg_shared.ur5 import ur5_urdf_path


class TcpKinematics:
    """Forward kinematics and the TCP Jacobian of the UR5 (world = the URDF root frame).

    The TCP frame is ``tool0`` translated by :func:`afrg_shared.cell.tcp_in_flange` (same
    orientation as the flange), i.e. exactly what the simulator reports as the TCP pose.
    """

    def __init__(self, geometry: CellGeometry) -> None:
        self.model = pin.buildModelFromUrdf(str(ur5_urdf_path()))
        tool0 = self.model.getFrameId("tool0")
        flange = self.model.frames[tool0]
        placement = flange.placement * pin.SE3(np.eye(3), tcp_in_flange(geometry))
        self.tcp_frame = self.model.addFrame(
            pin.Frame("afrg_tcp", flange.parentJoint, tool0, placement, pin.FrameType.OP_FRAME))
        self.data = self.model.createData()
        self.lower_limit_rad = np.array(self.model.lowerPositionLimit, dtype=float)
        self.upper_limit_rad = np.array(self.model.upperPositionLimit, dtype=float)

    def update(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """TCP position (3), rotation world <- TCP (3x3) and the 6x6 Jacobian at ``q_rad``.

        The Jacobian maps joint velocities to the TCP twist [linear; angular] expressed in the
        world axes at the TCP origin (``LOCAL_WORLD_ALIGNED``).
        """
        q = np.asarray(q_rad, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)  # also runs forward kinematics
        pin.updateFramePlacement(self.model, self.data, self.tcp_frame)
        jac = pin.getFrameJacobian(self.model, self.data, self.tcp_frame, pin.LOCAL_WORLD_ALIGNED)
        pose = self.data.oMf[self.tcp_frame]
        return pose.translation.copy(), pose.rotation.copy(), jac

    def tcp_pose(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation only."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        pose = self.data.oMf[self.tcp_frame]
        return pose.translation.copy(), pose.rotation.copy()


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that turns ``current`` into ``target``."""
    return pin.log3(target @ current.T)
