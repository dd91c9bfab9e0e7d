"""The shared home pose puts the TCP 20 mm above the edge start, well away from singularities."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from afrg_shared.cell import GRINDING_ROTATION, HOME_Q_RAD, CellGeometry, tcp_in_flange
from afrg_shared.ur5 import ur5_urdf_path


def _tcp_pose_and_jacobian(q: np.ndarray):
    geometry = CellGeometry()
    model = pin.buildModelFromUrdf(str(ur5_urdf_path()))
    data = model.createData()
    tool0 = model.getFrameId("tool0")
    pin.framesForwardKinematics(model, data, q)
    flange = data.oMf[tool0]
    tcp_pos = flange.translation + flange.rotation @ tcp_in_flange(geometry)
    jac = pin.computeFrameJacobian(model, data, q, tool0, pin.LOCAL_WORLD_ALIGNED)
    return geometry, model, tcp_pos, flange.rotation, jac


def test_home_pose_puts_tcp_20mm_above_edge_start_in_grinding_orientation():
    q = np.asarray(HOME_Q_RAD, dtype=float)
    geometry, _, tcp_pos, rotation, _ = _tcp_pose_and_jacobian(q)
    expected = np.array([geometry.workpiece_start_x_m + 0.005, geometry.workpiece_y_m,
                         geometry.workpiece_top_z_m + 0.02])
    np.testing.assert_allclose(tcp_pos, expected, atol=1e-6)
    np.testing.assert_allclose(rotation, GRINDING_ROTATION, atol=1e-6)


def test_home_pose_is_well_conditioned_and_inside_joint_limits():
    q = np.asarray(HOME_Q_RAD, dtype=float)
    _, model, _, _, jac = _tcp_pose_and_jacobian(q)
    assert np.all(q > model.lowerPositionLimit + 0.5) and np.all(q < model.upperPositionLimit - 0.5)
    assert np.linalg.svd(jac, compute_uv=False)[-1] > 0.1
    assert 0.3 < abs(q[4]) < np.pi - 0.3  # wrist_2 away from the wrist singularity
    assert 0.3 < abs(q[2]) < np.pi - 0.3  # elbow neither stretched nor folded
