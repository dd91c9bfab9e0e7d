"""The MuJoCo model of the cell: example-robot-data's UR5 URDF + rotary tool + workpiece.

MuJoCo loads the same URDF Pinocchio loads for the controller, once ``package://`` paths are
made absolute and the ``.dae`` visuals are dropped (the collision STLs serve as visuals). Fixed
links are kept (no static fusing) so ``tool0`` stays a body whose frame is the flange frame the
controller uses. Collisions are off: the arm-work contact is the grinding process model's job.

Joint servos: per joint an ``intvelocity`` actuator (integrates the commanded velocity into a
position reference, clamped to the joint range, with stiffness ``kp``) plus a ``velocity``
actuator (damping ``kv`` towards the commanded velocity): a PD loop with velocity feed-forward,
like the UR's speedj. Gravity is compensated by the bodies' ``gravcomp``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from afrg_shared.cell import CellGeometry, tcp_in_flange
from afrg_shared.ur5 import JOINT_NAMES, robots_dir, ur5_urdf_path

from .scenario import ArmSettings


@lru_cache(maxsize=1)
def ur5_urdf_for_mujoco() -> str:
    """The UR5 URDF text with absolute mesh paths and without the COLLADA visuals."""
    text = ur5_urdf_path().read_text()
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    share = robots_dir().parent.parent  # package://example-robot-data/... lives under share/
    return text.replace("package://", f"{share}/")


@dataclass(frozen=True)
class CellModel:
    model: mujoco.MjModel
    timestep_s: float
    tool_body: int
    tcp_site: int
    flange_site: int
    qpos_adr: np.ndarray
    dof_adr: np.ndarray


def _rgba(r, g, b, a=1.0):
    return [r, g, b, a]


def build_cell_model(geometry: CellGeometry, arm: ArmSettings, timestep_s: float) -> CellModel:
    """Compile the cell for a physics step of ``timestep_s``."""
    spec = mujoco.MjSpec.from_string(ur5_urdf_for_mujoco())
    spec.compiler.fusestatic = False
    spec.compiler.discardvisual = False
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
        g.rgba = _rgba(0.62, 0.66, 0.72)
    for b in spec.bodies:
        if b.name != "world":
            b.gravcomp = 1.0

    # --- rotary tool on the flange (tool0): spindle along flange z, TCP at (r, 0, L)
    tool0 = spec.body("tool0")
    tool = tool0.add_body(name="rotary_tool")
    tool.gravcomp = 1.0
    housing_len = max(geometry.tool_length_m - 0.02, 0.02)
    tool.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.018, housing_len / 2, 0],
                  pos=[0, 0, housing_len / 2], mass=0.55, rgba=_rgba(0.15, 0.15, 0.18),
                  contype=0, conaffinity=0, name="tool_housing")
    tool.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.003, 0.01, 0],
                  pos=[0, 0, geometry.tool_length_m - 0.01], mass=0.01, rgba=_rgba(0.7, 0.7, 0.7),
                  contype=0, conaffinity=0, name="collet")
    tool.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[geometry.disc_radius_m, geometry.disc_thickness_m / 2, 0],
                  pos=[0, 0, geometry.tool_length_m], mass=0.005, rgba=_rgba(0.55, 0.35, 0.25),
                  contype=0, conaffinity=0, name="disc")
    tcp = tcp_in_flange(geometry)
    tool.add_site(name="tcp", pos=list(map(float, tcp)), size=[0.002, 0, 0], rgba=_rgba(1, 0, 0))
    tool0.add_site(name="flange", pos=[0, 0, 0], size=[0.002, 0, 0])

    # --- the clamped bar: its top edge runs along +x at workpiece_top_z_m
    bar_depth = 0.03  # bar height below the edge (visual only)
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, name="workpiece",
        size=[geometry.workpiece_length_m / 2, geometry.workpiece_thickness_m / 2, bar_depth / 2],
        pos=[geometry.workpiece_start_x_m + geometry.workpiece_length_m / 2, geometry.workpiece_y_m,
             geometry.workpiece_top_z_m - bar_depth / 2],
        rgba=_rgba(0.78, 0.80, 0.84), contype=0, conaffinity=0)
    vise_top = geometry.workpiece_top_z_m - bar_depth
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, name="vise",
        size=[geometry.workpiece_length_m / 2 + 0.02, 0.03, max(vise_top, 0.01) / 2],
        pos=[geometry.workpiece_start_x_m + geometry.workpiece_length_m / 2, geometry.workpiece_y_m,
             max(vise_top, 0.01) / 2],
        rgba=_rgba(0.25, 0.3, 0.45), contype=0, conaffinity=0)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, name="floor", size=[1.5, 1.5, 0.05],
                            rgba=_rgba(0.35, 0.36, 0.38), contype=0, conaffinity=0)
    spec.worldbody.add_light(pos=[0.3, -0.6, 1.8], dir=[0, 0.3, -1], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_camera(name="overview", pos=[1.35, -0.95, 0.85], xyaxes=[0.58, 0.81, 0, -0.3, 0.22, 0.93])

    # --- joint servos
    # Actuators 0-5 integrate the velocity command (the position reference), 6-11 damp
    # towards it; the order matters: ctrl = [dq, dq].
    omega = 2.0 * math.pi * arm.servo_bandwidth_hz
    for name, armature in zip(JOINT_NAMES, arm.armature_kg_m2):
        joint = spec.joint(name)
        joint.armature = armature
        pos_servo = spec.add_actuator(name=f"{name}_ref", target=name,
                                      trntype=mujoco.mjtTrn.mjTRN_JOINT)
        pos_servo.set_to_intvelocity(kp=armature * omega * omega)
        pos_servo.ctrllimited = 1
        pos_servo.ctrlrange = [-arm.max_joint_speed_rad_s, arm.max_joint_speed_rad_s]
        pos_servo.actlimited = 1
        pos_servo.actrange = list(joint.range)
    for name, armature in zip(JOINT_NAMES, arm.armature_kg_m2):
        vel_servo = spec.add_actuator(name=f"{name}_vel", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        vel_servo.set_to_velocity(kv=2.0 * arm.servo_damping_ratio * omega * armature)
        vel_servo.ctrllimited = 1
        vel_servo.ctrlrange = [-arm.max_joint_speed_rad_s, arm.max_joint_speed_rad_s]

    model = spec.compile()
    qpos_adr = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
    dof_adr = np.array([model.jnt_dofadr[model.joint(n).id] for n in JOINT_NAMES])
    return CellModel(model=model, timestep_s=timestep_s, tool_body=model.body("rotary_tool").id,
                     tcp_site=model.site("tcp").id, flange_site=model.site("flange").id,
                     qpos_adr=qpos_adr, dof_adr=dof_adr)
