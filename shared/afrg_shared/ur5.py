"""The UR5 model that the simulator and the controller share (example-robot-data's URDF)."""

from __future__ import annotations

import functools
import math
import sys
from pathlib import Path

#: UR5 (CB3) Denavit-Hartenberg parameters, SPEC §5.
DH_D_M = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
DH_A_M = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
DH_ALPHA_RAD = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
               "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
MAX_JOINT_SPEED_RAD_S = math.pi  # 180 deg/s


@functools.cache
def robots_dir() -> Path:
    """The ``robots`` folder installed by the ``example-robot-data`` package (cmeel layout)."""
    for entry in map(Path, sys.path):
        candidate = entry / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if (candidate / "ur_description").is_dir():
            return candidate
    raise FileNotFoundError(
        "example-robot-data is not installed (pip install example-robot-data): the UR5 URDF "
        "and meshes come from it")


def ur5_urdf_path() -> Path:
    """Path of the UR5 URDF (``package://`` mesh paths are relative to :func:`robots_dir`)."""
    return robots_dir() / "ur_description" / "urdf" / "ur5_robot.urdf"


def ur5_urdf_with_stl_meshes(dest_dir: str | Path) -> Path:
    """Write a copy of the UR5 URDF whose meshes are absolute paths to the STL files.

    MuJoCo and rerun cannot resolve ``package://`` URIs and do not read the .dae visuals, so
    every mesh (visual and collision) points at the collision STL of its link.
    """
    import re

    root = robots_dir()
    text = ur5_urdf_path().read_text()

    def absolute_stl(match: re.Match) -> str:
        rel = match.group(1)
        rel = rel.replace("/visual/", "/collision/").replace(".dae", ".stl")
        return f'filename="{root / rel}"'

    text = re.sub(r'filename="package://example-robot-data/robots/([^"]+)"', absolute_stl, text)
    dest = Path(dest_dir) / "ur5_stl.urdf"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(text)
    return dest
