"""Geometry of the grinding cell that the simulator and the controller must agree on.

World frame = robot base frame, z up. The workpiece is a bar whose top edge runs along +x at
height ``workpiece_top_z_m``; the surface normal is +z (the tool presses down, along -z). The
rotary tool's spindle axis is the flange z axis; the disc sits ``tool_length_m`` out along it.
The disc axis is held parallel to the edge (world x), so the disc's periphery cuts a groove of
width ``disc_thickness_m`` along the edge. The TCP is the disc's contact point: the bottom of
the disc, i.e. ``disc_radius_m`` along flange x from the disc centre, with flange x pointing
down (world -z) in the grinding orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import setting


@dataclass(frozen=True)
class CellGeometry:
    tool_length_m: float = setting(0.12, lo=0.0, hi=0.5, help="flange to disc centre along flange z")
    disc_radius_m: float = setting(0.0125, lo=0.002, hi=0.05)
    disc_thickness_m: float = setting(0.002, lo=0.0005, hi=0.01)
    workpiece_start_x_m: float = setting(0.40, lo=-1.0, hi=1.0, help="edge start, world x")
    workpiece_length_m: float = setting(0.10, lo=0.01, hi=1.0, help="edge length along +x")
    workpiece_y_m: float = setting(0.20, lo=-1.0, hi=1.0, help="edge centre line, world y")
    workpiece_top_z_m: float = setting(0.15, lo=-0.5, hi=1.0, help="height of the unground edge")
    workpiece_thickness_m: float = setting(0.004, lo=0.0005, hi=0.05, help="bar thickness h (along y)")
    depth_resolution_m: float = setting(5e-5, lo=1e-6, hi=5e-4, help="spacing of the depth profile d(x)")


#: Rotation world <- tool (TCP frame) in the grinding orientation: columns are the tool's
#: x (down, towards the work), y, z (spindle axis, along the edge) axes in world coordinates.
GRINDING_ROTATION = np.array([[0.0, 0.0, 1.0],
                              [0.0, 1.0, 0.0],
                              [-1.0, 0.0, 0.0]])

#: The surface normal of the edge in the world frame (the force-controlled direction).
SURFACE_NORMAL = np.array([0.0, 0.0, 1.0])


def tcp_in_flange(geometry: CellGeometry) -> np.ndarray:
    """Position of the TCP (disc contact point) in the flange (tool0) frame."""
    return np.array([geometry.disc_radius_m, 0.0, geometry.tool_length_m])


#: Home joint angles (rad) of the UR5 (example-robot-data URDF, world = its root ``base_link``):
#: the TCP (tool0 frame + :func:`tcp_in_flange` of the default :class:`CellGeometry`) is 20 mm
#: above the edge start, at (workpiece_start_x_m + 5 mm, workpiece_y_m, workpiece_top_z_m +
#: 0.02) = (0.405, 0.20, 0.17) m, in :data:`GRINDING_ROTATION`.
#: Computed once with Pinocchio 4 (damped least-squares IK on the log6 pose error, converged to
#: < 1e-10 m / rad) from random starts; of the 8 IK branches we took the elbow-up, wrist-up one
#: facing the work (pan ~ +22 deg): wrist_2 at 112 deg (far from the wrist singularity at 0/180),
#: elbow at 134 deg (0.8 rad from its limit), smallest Jacobian singular value 0.17, and the same
#: branch reaches the whole edge (x up to start + length) down to 2 mm below the top without a
#: branch switch. tests/controller/test_home_pose.py re-checks this forward kinematics.
HOME_Q_RAD = (0.38531883, -1.6932899, 2.33193841, -0.63864852, 1.95611516, -1.57079633)
