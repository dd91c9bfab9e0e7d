"""The hybrid law: directions, orientation hold and joint limits of the resolved-rate step."""

from __future__ import annotations

import numpy as np

from afrg_controller.config import ControllerSettings
from afrg_controller.kinematics import TcpKinematics
from afrg_controller.law import HybridLaw
from afrg_shared.cell import GRINDING_ROTATION, HOME_Q_RAD, SURFACE_NORMAL, CellGeometry


def _law(**overrides) -> tuple[HybridLaw, TcpKinematics]:
    settings = ControllerSettings(**overrides)
    return HybridLaw(settings, SURFACE_NORMAL, 0.01), TcpKinematics(CellGeometry())


def _tcp_twist(kin, q, dq):
    _, _, jac = kin.update(q)
    return jac @ dq


def test_positive_force_error_moves_the_tcp_into_the_work_and_only_along_the_normal():
    law, kin = _law()
    q = np.array(HOME_Q_RAD)
    pos, rot, jac = kin.update(q)
    for _ in range(20):
        out = law.command(tcp_pos_m=pos, tcp_rot=rot, jacobian=jac, ref_pos_m=pos, ref_vel_m_s=np.zeros(3),
                          ref_rot=GRINDING_ROTATION, normal_mode="force", force_error_n=1.0)
    twist = _tcp_twist(kin, q, out.dq_rad_s)
    assert twist[2] < -1e-4  # presses down (−n)
    assert np.all(np.abs(twist[:2]) < 1e-3 * abs(twist[2]))
    assert np.all(np.abs(twist[3:]) < 0.01 * abs(twist[2]))  # rad/s vs m/s: DLS leaves a trace


def test_negative_force_error_backs_off():
    law, kin = _law()
    q = np.array(HOME_Q_RAD)
    pos, rot, jac = kin.update(q)
    out = law.command(tcp_pos_m=pos, tcp_rot=rot, jacobian=jac, ref_pos_m=pos, ref_vel_m_s=np.zeros(3),
                      ref_rot=GRINDING_ROTATION, normal_mode="force", force_error_n=-1.0)
    assert _tcp_twist(kin, q, out.dq_rad_s)[2] > 0


def test_tangential_position_error_is_corrected_but_normal_error_is_ignored_in_force_mode():
    law, kin = _law()
    q = np.array(HOME_Q_RAD)
    pos, rot, jac = kin.update(q)
    ref = pos + np.array([0.001, -0.001, 0.01])  # 10 mm normal offset must not matter
    out = law.command(tcp_pos_m=pos, tcp_rot=rot, jacobian=jac, ref_pos_m=ref, ref_vel_m_s=np.zeros(3),
                      ref_rot=GRINDING_ROTATION, normal_mode="force", force_error_n=0.0)
    twist = _tcp_twist(kin, q, out.dq_rad_s)
    assert twist[0] > 0 and twist[1] < 0
    assert abs(twist[2]) < 1e-3 * abs(twist[0])


def test_orientation_error_is_turned_back():
    law, kin = _law()
    q = np.array(HOME_Q_RAD)
    q[5] += 0.02  # twist the wrist
    pos, rot, jac = kin.update(q)
    out = law.command(tcp_pos_m=pos, tcp_rot=rot, jacobian=jac, ref_pos_m=pos, ref_vel_m_s=np.zeros(3),
                      ref_rot=GRINDING_ROTATION, normal_mode="position")
    assert out.dq_rad_s[5] < 0


def test_joint_speed_and_acceleration_limits_hold_for_a_huge_twist():
    law, kin = _law(max_joint_speed_rad_s=0.5, max_joint_accel_rad_s2=5.0)
    q = np.array(HOME_Q_RAD)
    _, _, jac = kin.update(q)
    previous = np.zeros(6)
    for _ in range(30):
        dq, saturated = law.resolve(jac, np.array([1.0, 0.0, -1.0, 0.0, 0.0, 0.0]))
        assert saturated
        assert np.max(np.abs(dq)) <= 0.5 + 1e-12
        assert np.max(np.abs(dq - previous)) <= 5.0 * 0.01 + 1e-12
        previous = dq
    # scaling keeps the direction of the TCP motion
    twist = jac @ dq
    assert np.allclose(twist[:3] / np.linalg.norm(twist[:3]), np.array([1, 0, -1]) / np.sqrt(2), atol=0.02)
