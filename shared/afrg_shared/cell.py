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
