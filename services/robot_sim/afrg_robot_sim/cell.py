"""The in-process simulated grinding cell (no Zenoh): reset, then step with joint velocities.

    from afrg_robot_sim.cell import SimulatedCell, Scenario, load_scenario
    cell = SimulatedCell(Scenario(material="aa6061", seed=3), control_rate_hz=100.0)
    obs = cell.reset()                  # Observation of tick 0
    obs = cell.step(dq_cmd_rad_s)       # one control period; Observation of the next tick

One control period runs the arm (MuJoCo, a few physics steps in one C call, loaded by the
previous period's mean contact wrench), then the grinding process in sub-steps along the TCP
path the arm took, offering the contact wrench to the F/T sensor at every sub-step, then the
contact microphone renders the period's audio from the process state at the sub-step instants.
Tick ``i`` is at ``t = i / f_c``; its audio chunk holds the samples ``[S(i-1), S(i))`` with
``S(i) = floor(i * fs / f_c)`` (tick 0's chunk is empty).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from afrg_shared import cell as shared_cell
from afrg_shared.cell import SURFACE_NORMAL, tcp_in_flange
from afrg_shared.messages import MAX_FORCE_N, AudioChunk, ProcessTruth, RobotState, Wrench

from .ft_sensor import FtSensor
from .model import CellModel, build_cell_model
from .process import GrindingProcess
from .scenario import Scenario, load_scenario

__all__ = ["SimulatedCell", "Scenario", "load_scenario", "Observation", "home_q_rad"]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs ~20 us of generality per call)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def home_q_rad() -> np.ndarray:
    """Start pose: the TCP 20 mm above the start of the edge in the grinding orientation."""
    return np.array(shared_cell.HOME_Q_RAD, dtype=float)


class Observation:
    """Everything the cell publishes for one tick.

    The four messages are built (and validated) on first access, so a consumer that reads only
    some of them does not pay for the others.
    """

    __slots__ = ("tick", "t", "_raw", "_robot_state", "_wrench", "_audio", "_truth")

    def __init__(self, tick: int, t: float, raw: dict) -> None:
        self.tick = tick
        self.t = t
        self._raw = raw
        self._robot_state = self._wrench = self._audio = self._truth = None

    @property
    def robot_state(self) -> RobotState:
        if self._robot_state is None:
            r = self._raw
            self._robot_state = RobotState(seq=self.tick, t=self.t, tick=self.tick, q_rad=r["q"],
                                           dq_rad_s=r["dq"], tcp_pos_m=r["tcp"], tcp_quat_wxyz=r["quat"])
        return self._robot_state

    @property
    def wrench(self) -> Wrench:
        if self._wrench is None:
            r = self._raw
            self._wrench = Wrench(seq=self.tick, t=self.t, tick=self.tick, force_n=r["force"],
                                  torque_nm=r["torque"], normal_force_n=r["normal_force"])
        return self._wrench

    @property
    def audio(self) -> AudioChunk:
        if self._audio is None:
            r = self._raw
            self._audio = AudioChunk(seq=self.tick, t=r["audio_t"], tick=self.tick,
                                     sample_rate_hz=r["fs"], start_sample=r["start_sample"],
                                     samples=r["samples"], source="sim")
        return self._audio

    @property
    def truth(self) -> ProcessTruth:
        if self._truth is None:
            r = self._raw
            self._truth = ProcessTruth(seq=self.tick, t=self.t, tick=self.tick, depth_mm=r["depth_mm"],
                                       **r["truth"])
        return self._truth

    def messages(self) -> tuple[AudioChunk, Wrench, ProcessTruth, RobotState]:
        """The tick's messages in lock-step publishing order."""
        return self.audio, self.wrench, self.truth, self.robot_state


class CommandError(ValueError):
    """A joint velocity command that is not a finite 6-vector."""


class SimulatedCell:
    """The simulated cell of :mod:`afrg_robot_sim` (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
        Material, disc, acoustics, seed and physical parameters.
    control_rate_hz : float
        Control frequency f_c; one :meth:`step` advances ``1 / f_c`` seconds.
    microphone_factory : callable, optional
        ``factory(settings, seed)`` returning an object with the ``ContactMicrophone.render``
        interface; defaults to :class:`afrg_robot_sim.sound.ContactMicrophone`.
    """

    def __init__(self, scenario: Scenario, control_rate_hz: float = 100.0, *,
                 microphone_factory=None) -> None:
        if not (control_rate_hz > 0 and math.isfinite(control_rate_hz)):
            raise ValueError(f"control_rate_hz = {control_rate_hz!r} must be a positive number")
        self.scenario = scenario
        self.control_rate_hz = float(control_rate_hz)
        self.period_s = 1.0 / self.control_rate_hz
        n_phys = max(1, math.ceil(self.period_s / scenario.arm.physics_timestep_s - 1e-9))
        self.n_physics_steps = n_phys
        self.n_substeps = max(1, math.ceil(self.period_s / scenario.contact.process_substep_s - 1e-9))
        self.substep_s = self.period_s / self.n_substeps
        self.cell_model: CellModel = build_cell_model(scenario.geometry, scenario.arm, self.period_s / n_phys)
        self.model = self.cell_model.model
        self.data = mujoco.MjData(self.model)
        self.process = GrindingProcess(scenario)
        self.max_joint_speed_rad_s = scenario.arm.max_joint_speed_rad_s
        self.sample_rate_hz = int(scenario.microphone.sample_rate_hz)
        if microphone_factory is None:
            from .sound import ContactMicrophone
            microphone_factory = ContactMicrophone
        self._microphone_factory = microphone_factory
        self._tcp_in_flange = tcp_in_flange(scenario.geometry)
        self._normal = np.asarray(SURFACE_NORMAL, dtype=float)
        self._home = home_q_rad()
        self._apply_contact_force = scenario.arm.apply_contact_force
        self._normal_list = self._normal.tolist()
        self._tcp_in_flange_list = self._tcp_in_flange.tolist()
        friction = np.array([0.0, -1.0, 0.0])
        self._wrench_t = np.concatenate([friction, _cross(self._tcp_in_flange, friction)])
        #: commands whose speed was scaled down to the joint speed limit
        self.clamped_commands = 0
        self.reset()

    # ------------------------------------------------------------------ lifecycle

    def reset(self) -> Observation:
        """Start over (same scenario, same seed); return the observation of tick 0."""
        m, d, cm = self.model, self.data, self.cell_model
        mujoco.mj_resetData(m, d)
        d.qpos[cm.qpos_adr] = self._home
        d.act[:] = self._home
        d.ctrl[:] = 0.0
        mujoco.mj_forward(m, d)
        self.process.reset()
        ft_seq, mic_seq = np.random.SeedSequence(self.scenario.seed).spawn(2)
        self.ft_sensor = FtSensor(self.scenario.ft_sensor, np.random.default_rng(ft_seq))
        self.microphone = self._microphone_factory(self.scenario.microphone,
                                                   int(mic_seq.generate_state(1, np.uint32)[0]))
        self.tick = 0
        self._force_world = None  # mean contact force of the last period (world), None = none
        self.data.xfrc_applied[:] = 0.0
        self._arm_loaded = False
        self._tcp = d.site_xpos[cm.tcp_site].copy()
        self._update_wrench_basis()
        self.ft_sensor.offer(0.0, 0.0, 0.0)
        self._n_rows = self.n_substeps + 1
        self._omega = np.empty(self._n_rows)
        self._power = np.empty(self._n_rows)
        self._fn = np.empty(self._n_rows)
        self._ft = [0.0] * self.n_substeps
        return self._observe(np.zeros(0, dtype=np.float32), 0)

    # ------------------------------------------------------------------ stepping

    def validate_command(self, dq_cmd_rad_s) -> np.ndarray:
        """A finite 6-vector of joint speeds, scaled down (direction kept) to the speed limit.

        Raises :class:`CommandError` for anything else.
        """
        if type(dq_cmd_rad_s) is np.ndarray and dq_cmd_rad_s.shape == (6,) and dq_cmd_rad_s.dtype == np.float64:
            values = dq_cmd_rad_s.tolist()  # fast path: Python floats beat numpy reductions on 6 items
            total = sum(values)
            if total - total != 0.0:
                raise CommandError("joint velocity command contains NaN or Inf")
            peak = max(max(values), -min(values))
            if peak <= self.max_joint_speed_rad_s:
                return dq_cmd_rad_s.copy()
        try:
            dq = np.array(dq_cmd_rad_s, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise CommandError(f"joint velocity command is not numeric: {exc}") from None
        if dq.shape != (6,):
            raise CommandError(f"joint velocity command must have 6 entries, got {dq.size}")
        if not np.isfinite(dq).all():
            raise CommandError("joint velocity command contains NaN or Inf")
        peak = float(np.abs(dq).max())
        if peak > self.max_joint_speed_rad_s:
            dq *= self.max_joint_speed_rad_s / peak
            self.clamped_commands += 1
        return dq

    def step(self, dq_cmd_rad_s) -> Observation:
        """Apply a joint velocity command (rad/s) for one control period; observe the next tick."""
        dq = self.validate_command(dq_cmd_rad_s)
        m, d, cm = self.model, self.data, self.cell_model
        d.ctrl[:6] = dq
        d.ctrl[6:] = dq
        f = self._force_world
        if self._apply_contact_force and f is not None:
            d.xfrc_applied[cm.tool_body, :3] = f
            d.xfrc_applied[cm.tool_body, 3:] = _cross(self._tcp - d.xipos[cm.tool_body], f)
            self._arm_loaded = True
        elif self._arm_loaded:  # the disc left the work: unload the arm
            d.xfrc_applied[cm.tool_body] = 0.0
            self._arm_loaded = False
        mujoco.mj_step(m, d, nstep=self.n_physics_steps)
        mujoco.mj_kinematics(m, d)
        tcp_end = d.site_xpos[cm.tcp_site].copy()
        x0, y0, z0 = self._tcp.tolist()
        x1, y1, z1 = tcp_end.tolist()

        proc = self.process
        t0 = self.tick * self.period_s
        dt = self.substep_s
        n = self.n_substeps
        fn_rows, ft_rows = self._fn, self._ft
        proc.advance_period(t0, dt, n, (x0, y0, z0), (x1, y1, z1), self._omega, self._power, fn_rows, ft_rows)
        offer = self.ft_sensor.offer
        for k in range(1, n + 1):
            offer(t0 + k * dt, fn_rows[k], ft_rows[k - 1])
        fn_sum = float(fn_rows[1:].sum())
        ft_sum = float(sum(ft_rows))
        self._tcp = tcp_end
        self._update_wrench_basis()
        if fn_sum > 0.0:
            self._force_world = (fn_sum / n) * self._normal + (ft_sum / n) * self._friction_dir_world
        else:
            self._force_world = None

        self.tick += 1
        s0 = self._sample_index(self.tick - 1)
        n_samples = self._sample_index(self.tick) - s0
        samples = self.microphone.render(self._omega, self._power, fn_rows, n_samples)
        return self._observe(samples, s0)

    # ------------------------------------------------------------------ views

    def _sample_index(self, tick: int) -> int:
        return int(math.floor(tick * self.sample_rate_hz / self.control_rate_hz + 1e-9))

    def _update_wrench_basis(self) -> None:
        """Flange-frame wrenches of a unit normal force and a unit friction force at the TCP."""
        d, cm = self.data, self.cell_model
        r = d.site_xmat[cm.flange_site].tolist()  # row-major world <- flange
        # The disc spins about +tool z; its rim moves along +tool y at the contact, so friction
        # on the disc points along -tool y (tool axes = flange axes).
        self._friction_dir_world = np.array([-r[1], -r[4], -r[7]])
        n0, n1, n2 = self._normal_list
        f_n = (r[0] * n0 + r[3] * n1 + r[6] * n2, r[1] * n0 + r[4] * n1 + r[7] * n2,
               r[2] * n0 + r[5] * n1 + r[8] * n2)  # the world normal in flange coordinates
        self._normal_in_flange = f_n
        p0, p1, p2 = self._tcp_in_flange_list
        self._wrench_n = np.array([f_n[0], f_n[1], f_n[2], p1 * f_n[2] - p2 * f_n[1],
                                   p2 * f_n[0] - p0 * f_n[2], p0 * f_n[1] - p1 * f_n[0]])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (m) and rotation matrix (world <- tool) now."""
        d, cm = self.data, self.cell_model
        return d.site_xpos[cm.tcp_site].copy(), d.site_xmat[cm.tcp_site].reshape(3, 3).copy()

    def tcp_jacobian(self) -> np.ndarray:
        """6x6 Jacobian (linear; angular, world frame) of the TCP w.r.t. the six joints."""
        m, d, cm = self.model, self.data, self.cell_model
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, cm.tcp_site)
        return np.vstack([jacp[:, cm.dof_adr], jacr[:, cm.dof_adr]])

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.cell_model.qpos_adr].copy()

    def _observe(self, samples: np.ndarray, start_sample: int) -> Observation:
        d, cm, proc = self.data, self.cell_model, self.process
        tick = self.tick
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[cm.tcp_site])
        reading = self.ft_sensor.read(self._wrench_n, self._wrench_t)
        fx, fy, fz = reading[:3].tolist()
        a0, a1, a2 = self._normal_in_flange
        raw = {
            "q": d.qpos[cm.qpos_adr], "dq": d.qvel[cm.dof_adr], "tcp": d.site_xpos[cm.tcp_site].copy(),
            "quat": quat, "force": reading[:3], "torque": reading[3:],
            "normal_force": a0 * fx + a1 * fy + a2 * fz,
            "audio_t": start_sample / self.sample_rate_hz, "fs": self.sample_rate_hz,
            "start_sample": start_sample, "samples": samples,
            "depth_mm": (proc.depth_m * 1e3).astype(np.float32),
            "truth": {"tool_speed_rad_s": proc.omega, "mu": proc.mu, "sharpness": proc.sharpness,
                      # beyond the message range only if the arm is driven centimetres into the bar
                      "fn_true_n": min(proc.fn, MAX_FORCE_N), "ft_true_n": min(proc.ft, MAX_FORCE_N), "in_contact": proc.in_contact,
                      "removed_volume_mm3": proc.removed_volume_mm3, "depth_x0_m": proc.x0_m,
                      "depth_dx_m": proc.dx_m},
        }
        return Observation(tick, tick * self.period_s, raw)
