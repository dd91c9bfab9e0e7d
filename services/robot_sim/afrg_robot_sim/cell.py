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
from typing import Iterator

import mujoco
import numpy as np

from afrg_shared import cell as shared_cell
from afrg_shared.cell import SURFACE_NORMAL, tcp_in_flange
from afrg_shared.messages import MAX_FORCE_N, ArmWrench, AudioChunk, Message, ProcessTruth, RobotState, Wrench

from .arm_wrench import ArmWrenchModel
from .faults import FaultSchedule
from .ft_sensor import FtSensor
from .model import CellModel, build_cell_model
from .process import GrindingProcess, numpy_sum
from .scenario import Scenario, load_scenario
from .units import unit_rng

__all__ = ["SimulatedCell", "Scenario", "load_scenario", "Observation", "home_q_rad"]

_FLOAT64 = np.dtype(np.float64)  # native float64 arrays carry this very object (an identity test)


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

    The step stores plain snapshots (floats, lists, the sample array and a copy-on-write depth
    profile); the four messages are built (and validated) on first access, so a consumer that
    reads only some of them does not pay for the others.
    """

    __slots__ = ("tick", "t", "_state", "_ft", "_sound", "_process", "_depth_m",
                 "_robot_state", "_wrench", "_audio", "_truth", "_arm", "_arm_wrench")

    def __init__(self, tick: int, t: float, state: tuple, ft: tuple, sound: tuple, process: tuple,
                 depth_m: np.ndarray, arm: tuple | None = None) -> None:
        self.tick = tick
        self.t = t
        self._state = state  # (q, dq, tcp position, tcp rotation matrix row-major): lists
        self._ft = ft  # (reading [fx fy fz tx ty tz], normal force); None: no F/T sensor
        self._sound = sound  # (time of the first sample, sample rate, start sample, samples)
        self._process = process  # ProcessTruth's scalars, in its field order
        self._depth_m = depth_m  # not written to again (GrindingProcess.share_depth)
        self._robot_state = self._wrench = self._audio = self._truth = None
        self._arm = arm  # the arm's TCP wrench estimate (force, torque, normal force); None: none
        self._arm_wrench = None

    def _tcp_quat(self) -> np.ndarray:
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.array(self._state[3]))
        return quat

    def _make_robot_state(self, t: float) -> RobotState:
        q, dq, tcp, _ = self._state
        return RobotState(seq=self.tick, t=t, tick=self.tick, q_rad=np.array(q), dq_rad_s=np.array(dq),
                          tcp_pos_m=np.array(tcp), tcp_quat_wxyz=self._tcp_quat())

    def _make_wrench(self, t: float) -> Wrench | None:
        if self._ft is None:  # no F/T sensor in this cell
            return None
        reading, normal_force = self._ft
        return Wrench(seq=self.tick, t=t, tick=self.tick, force_n=np.array(reading[:3]),
                      torque_nm=np.array(reading[3:]), normal_force_n=normal_force)

    def _make_arm_wrench(self, t: float) -> ArmWrench | None:
        if self._arm is None:
            return None
        force, torque, normal = self._arm
        return ArmWrench(seq=self.tick, t=t, tick=self.tick, force_n=np.array(force), torque_nm=np.array(torque),
                         normal_force_n=normal, source="robot_sim")

    def _make_audio(self, t: float) -> AudioChunk:
        _, fs, start_sample, samples = self._sound
        return AudioChunk(seq=self.tick, t=t, tick=self.tick, sample_rate_hz=fs,
                          start_sample=start_sample, samples=samples, source="sim")

    def _make_truth(self, t: float) -> ProcessTruth:
        (omega, mu, sharpness, fn, ft, in_contact, removed_mm3, x0, dx, supply, temperature, radius,
         wear_flat, loading, u_j_mm3, contact_fraction) = self._process
        return ProcessTruth(
            seq=self.tick, t=t, tick=self.tick, tool_speed_rad_s=omega, mu=mu, sharpness=sharpness,
            # beyond the message range only if the arm is driven centimetres into the bar
            fn_true_n=min(fn, MAX_FORCE_N), ft_true_n=min(ft, MAX_FORCE_N), in_contact=in_contact,
            removed_volume_mm3=removed_mm3, depth_x0_m=x0, depth_dx_m=dx,
            depth_mm=(self._depth_m * 1e3).astype(np.float32), supply_voltage_ratio=supply,
            winding_temperature_c=temperature, disc_radius_m=radius, wear_flat_fraction=wear_flat,
            loading=loading, specific_energy_j_mm3=u_j_mm3, contact_fraction=contact_fraction)

    def values(self) -> dict:
        """The tick's values as arrays and floats, no message built (nor validated): for an
        in-process consumer that records every tick (``afrg dataset collect``), where building
        the four messages would cost a third of the time."""
        q, dq, tcp, _ = self._state
        reading, normal_force = self._ft if self._ft is not None else (None, None)
        audio_t, fs, start_sample, samples = self._sound
        omega, mu, sharpness, fn, ft, in_contact = self._process[:6]
        return {"q": np.array(q), "dq": np.array(dq), "tcp": np.array(tcp), "quat": self._tcp_quat(),
                # None without an F/T sensor (ft_sensor.enabled = false)
                "force": None if reading is None else np.array(reading[:3]),
                "torque": None if reading is None else np.array(reading[3:]), "normal_force": normal_force,
                "audio_t": audio_t, "fs": fs, "start_sample": start_sample, "samples": samples,
                "truth": {"fn_true_n": fn, "ft_true_n": ft, "tool_speed_rad_s": omega, "mu": mu,
                          "sharpness": sharpness, "in_contact": in_contact,
                          "supply_voltage_ratio": self._process[9], "disc_radius_m": self._process[11],
                          "specific_energy_j_mm3": self._process[14]}}

    @property
    def robot_state(self) -> RobotState:
        if self._robot_state is None:
            self._robot_state = self._make_robot_state(self.t)
        return self._robot_state

    @property
    def wrench(self) -> Wrench | None:
        """The F/T reading; None in a cell without F/T sensor (``ft_sensor.enabled = false``)."""
        if self._wrench is None:
            self._wrench = self._make_wrench(self.t)
        return self._wrench

    @property
    def arm_wrench(self) -> ArmWrench | None:
        """The arm's own TCP wrench estimate (``arm_wrench.enabled``; None without it or at a
        singular pose)."""
        if self._arm_wrench is None:
            self._arm_wrench = self._make_arm_wrench(self.t)
        return self._arm_wrench

    @property
    def audio(self) -> AudioChunk:
        if self._audio is None:
            self._audio = self._make_audio(self._sound[0])
        return self._audio

    @property
    def truth(self) -> ProcessTruth:
        if self._truth is None:
            self._truth = self._make_truth(self.t)
        return self._truth

    def messages(self, stamp_s: float | None = None) -> tuple[Message, ...]:
        """The tick's messages in lock-step publishing order: ``AudioChunk``, ``Wrench``,
        ``ProcessTruth``, ``RobotState`` (no ``Wrench`` in a cell without F/T sensor).

        With ``stamp_s`` (real-time mode: monotonic wall time) the messages are built afresh
        with ``t = stamp_s``, the audio chunk's ``t`` being its first sample's,
        ``stamp_s - duration`` (not below 0); without it they are the cached ones, stamped with
        simulation time.
        """
        return tuple(self.iter_messages(stamp_s))

    def iter_messages(self, stamp_s: float | None = None, *, arm: bool = False) -> Iterator[Message]:
        """:meth:`messages` one at a time, each built when it is reached: a publisher sends the
        audio chunk (the head of the lock-step chain) before the other three are built. With
        ``arm``, the arm's ``ArmWrench`` comes before the ``RobotState`` (when the tick has one)."""
        if stamp_s is None:
            yield self.audio
            if self._ft is not None:
                yield self.wrench
            yield self.truth
            if arm and self.arm_wrench is not None:
                yield self.arm_wrench
            yield self.robot_state
            return
        _, fs, _, samples = self._sound
        yield self._make_audio(max(0.0, stamp_s - samples.size / fs))
        if self._ft is not None:
            yield self._make_wrench(stamp_s)
        yield self._make_truth(stamp_s)
        if arm and self._arm is not None:
            yield self._make_arm_wrench(stamp_s)
        yield self._make_robot_state(stamp_s)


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
        interface (it is given lists of K floats); defaults to
        :class:`afrg_robot_sim.sound.ContactMicrophone`.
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
        # S(i) = floor(i * fs / f_c) is exactly i * (fs / f_c) when f_c is a whole number of
        # hertz dividing fs (100 Hz at 96 kHz: 960 samples a tick)
        fc = self.control_rate_hz
        exact = fc.is_integer() and self.sample_rate_hz % int(fc) == 0
        self._samples_per_tick = self.sample_rate_hz // int(fc) if exact else 0
        # the audio clock of this mount's chain: its ADC runs (1 + skew) fast and its samples
        # lag the robot's clock by a fixed delay
        clock = scenario.audio_clock
        self.audio_skew, self.audio_delay_s = 0.0, 0.0
        if scenario.effects.on("clock_offset"):
            rng = unit_rng("mic_mount", scenario.mic_mount, "clock")
            self.audio_delay_s = float(rng.uniform(0.0, clock.max_offset_s))
            limit = clock.skew_limit_ppm * 1e-6
            self.audio_skew = max(-limit, min(limit, float(rng.standard_normal()) * clock.skew_sigma_ppm * 1e-6))
        if self.audio_skew != 0.0:
            self._samples_per_tick = 0
        self._audio_delay_samples = int(round(self.audio_delay_s * self.sample_rate_hz))
        if microphone_factory is None:
            from .sound import ContactMicrophone
            microphone_factory = ContactMicrophone
        self._microphone_factory = microphone_factory
        self._tcp_in_flange = tcp_in_flange(scenario.geometry)
        self._normal = np.asarray(SURFACE_NORMAL, dtype=float)
        self._home = home_q_rad()
        self._apply_contact_force = scenario.arm.apply_contact_force
        #: whether the cell has a wrist F/T sensor (``ft_sensor.enabled``): without one no
        #: observation carries a Wrench (the sensor is still built, so the other streams' noise is
        #: drawn as with it, but never sampled)
        self.has_ft = bool(scenario.ft_sensor.enabled)
        #: whether the arm publishes its own TCP wrench estimate (``arm_wrench.enabled``)
        self.has_arm_wrench = bool(scenario.arm_wrench.enabled)
        self.faults = FaultSchedule(scenario.faults, self.sample_rate_hz)
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._normal_list = self._normal.tolist()
        self._tcp_in_flange_list = self._tcp_in_flange.tolist()
        friction = np.array([0.0, -1.0, 0.0])
        self._wrench_t = np.concatenate([friction, _cross(self._tcp_in_flange, friction)]).tolist()
        # Views into MjData, taken once: MuJoCo never reallocates them, and each attribute
        # access of the bindings builds a new array object (~0.3 us).
        d, cm = self.data, self.cell_model
        self._ctrl_pair = d.ctrl.reshape(2, -1)  # ctrl = [dq, dq]: position and velocity servos
        self._xfrc_tool = d.xfrc_applied[cm.tool_body]
        self._xipos_tool = d.xipos[cm.tool_body]
        self._tcp_xpos = d.site_xpos[cm.tcp_site]
        self._tcp_xmat = d.site_xmat[cm.tcp_site]
        self._flange_xmat = d.site_xmat[cm.flange_site]
        self._ctrl_pair_is_view = np.shares_memory(self._ctrl_pair, d.ctrl)
        self._read_q = _list_reader(d.qpos, cm.qpos_adr)
        self._read_dq = _list_reader(d.qvel, cm.dof_adr)
        self._depth_x0_m, self._depth_dx_m = self.process.x0_m, self.process.dx_m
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
        # (a third child for the arm's estimate: the first two streams are those of spawn(2))
        ft_seq, mic_seq, arm_seq = np.random.SeedSequence(self.scenario.seed).spawn(3)
        self.arm_wrench_model = ArmWrenchModel(self.scenario.arm_wrench, np.random.default_rng(arm_seq))
        self.faults.reset()
        self._tau_c_nominal = getattr(self.process, "tau_c", 0.0)
        # the offsets' stream is a child of the noise stream's seed (the noise stays as it was)
        self.ft_sensor = FtSensor(self.scenario.ft_sensor, np.random.default_rng(ft_seq),
                                  effects=self.scenario.effects, drift_rng=np.random.default_rng(ft_seq.spawn(1)[0]))
        from .sound import ContactMicrophone, SoundCell, SoundState
        sc, mic_seed = self.scenario, int(mic_seq.generate_state(1, np.uint32)[0])
        self._sound_state = None  # a custom microphone factory gets today's render call
        if self._microphone_factory is ContactMicrophone:
            disc_imbalance = float(getattr(getattr(self.process, "disc", None), "imbalance", 1.0))
            self.microphone = ContactMicrophone(sc.microphone, mic_seed, cell=SoundCell(
                material=sc.material, tool_unit=sc.tool_unit, mic_mount=sc.mic_mount, factory=sc.factory,
                disc_imbalance=disc_imbalance, effects=sc.effects, bar_length_m=sc.geometry.workpiece_length_m))
            self._sound_state = SoundState(self.n_substeps + 1)
            self._bar_start_x_m = self.process.x0_m - 0.5 * self.process.dx_m
        else:
            self.microphone = self._microphone_factory(sc.microphone, mic_seed)
        self.tick = 0
        self._force_world = None  # mean contact force of the last period (world), None = none
        self.data.xfrc_applied[:] = 0.0
        self._arm_loaded = False
        self._tcp = self._tcp_xpos.tolist()
        self._update_wrench_basis()
        self.ft_sensor.offer(0.0, 0.0, 0.0)
        # the process's rows of a period (now, then each sub-step's end): plain lists, since
        # they are written element by element and read as floats
        self._n_rows = self.n_substeps + 1
        self._omega = [0.0] * self._n_rows
        self._power = [0.0] * self._n_rows
        self._fn = [0.0] * self._n_rows
        self._ft = [0.0] * self.n_substeps
        # disc angle (rad) and the amplitude of the normal-force ripple at the rotation
        # frequency (N: the run-out's fundamental, 0 off contact) at the same row instants
        self._theta = [0.0] * self._n_rows
        self._ripple = [0.0] * self._n_rows
        self._sample_end = 0
        # the samples still in the audio chain's delay: sound of the free-running tool before t = 0
        w = self.process.omega
        self._audio_pending = (self.microphone.render([w, w], [0.0, 0.0], [0.0, 0.0], self._audio_delay_samples)
                               if self._audio_delay_samples else None)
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
        dq = dq_cmd_rad_s
        # fast path of validate_command without its defensive copy: dq is only read, right here
        if not (type(dq) is np.ndarray and dq.dtype is _FLOAT64 and dq.shape == (6,)):
            dq = self.validate_command(dq)
        else:
            values = dq.tolist()
            total = sum(values)
            if total - total != 0.0 or max(max(values), -min(values)) > self.max_joint_speed_rad_s:
                dq = self.validate_command(dq)  # raises, or scales down and counts
        if self._ctrl_pair_is_view:
            self._ctrl_pair[...] = dq  # (Ellipsis: the cheapest whole-array assignment)
        else:  # pragma: no cover - the bindings always expose ctrl as one contiguous array
            self.data.ctrl[:6] = dq
            self.data.ctrl[6:] = dq
        f = self._force_world
        if self._apply_contact_force and f is not None:
            # the mean contact force of the last period at the TCP, as a wrench on the tool body
            f0, f1, f2 = f
            p0, p1, p2 = self._tcp
            c0, c1, c2 = self._xipos_tool.tolist()
            r0, r1, r2 = p0 - c0, p1 - c1, p2 - c2
            self._xfrc_tool[...] = (f0, f1, f2, r1 * f2 - r2 * f1, r2 * f0 - r0 * f2, r0 * f1 - r1 * f0)
            self._arm_loaded = True
        elif self._arm_loaded:  # the disc left the work: unload the arm
            self._xfrc_tool[...] = 0.0
            self._arm_loaded = False
        m, d = self.model, self.data
        mujoco.mj_step(m, d, nstep=self.n_physics_steps)
        mujoco.mj_kinematics(m, d)
        tcp_end = self._tcp_xpos.tolist()

        t0 = self.tick * self.period_s
        if self.faults.enabled:
            self._apply_fault(t0)
        dt = self.substep_s
        n = self.n_substeps
        fn_rows, ft_rows = self._fn, self._ft
        self.process.advance_period(t0, dt, n, self._tcp, tcp_end, self._omega, self._power, fn_rows, ft_rows,
                                    self._theta, self._ripple)
        if self.has_ft:
            self.ft_sensor.offer_period(t0, dt, fn_rows, ft_rows, self._theta, self._omega, self._ripple)
        self._tcp = tcp_end
        self._update_wrench_basis()
        fn_sum = numpy_sum(fn_rows[1:])  # (as numpy summed the rows when they were an array)
        if fn_sum > 0.0:
            fn_mean, ft_mean = fn_sum / n, sum(ft_rows) / n
            n0, n1, n2 = self._normal_list
            d0, d1, d2 = self._friction_dir_world
            self._force_world = (fn_mean * n0 + ft_mean * d0, fn_mean * n1 + ft_mean * d1,
                                 fn_mean * n2 + ft_mean * d2)
        else:
            self._force_world = None

        self.tick += 1
        s0 = self._sample_end
        if self._samples_per_tick:  # an integer number of samples per tick: S(i) = i * that
            self._sample_end = s1 = s0 + self._samples_per_tick
        else:
            self._sample_end = s1 = self._sample_index(self.tick)
        st = self._sound_state
        if st is None:
            samples = self.microphone.render(self._omega, self._power, fn_rows, s1 - s0)
        else:  # what the realistic microphone hears beyond the knots (sound.SoundState)
            proc = self.process
            st.runout_force_n = self._ripple
            st.load_fraction = getattr(proc, "load_fraction", 0.0)
            st.wear_flat_fraction = getattr(proc, "wear_flat_fraction", 0.0)
            st.loading = getattr(proc, "loading", 0.0)
            st.in_contact = proc.in_contact
            st.contact_x_m = self._tcp[0] - self._bar_start_x_m if proc.in_contact else math.nan
            st.joint_speeds_rad_s = self._read_dq()
            st.q_rad = self._read_q()
            samples = self.microphone.render(self._omega, self._power, fn_rows, s1 - s0, st)
        samples = self._delayed(samples)
        if self.faults.active != "none":
            samples = self.faults.samples(samples)
        return self._observe(samples, s0 + self.faults.sample_offset)

    # ------------------------------------------------------------------ views

    def _apply_fault(self, t0: float) -> None:
        """The fault schedule's state for the period from ``t0`` (scenario ``[faults]``)."""
        kind = self.faults.update(t0, self.process.in_contact)
        if hasattr(self.process, "tau_c"):
            brake = self.scenario.faults.stall_brake_torque_ratio * self.process.tau_s if kind == "stall" else 0.0
            self.process.tau_c = self._tau_c_nominal + brake

    def _arm_estimate(self) -> tuple | None:
        """The arm's TCP wrench estimate of this tick (``ArmWrenchModel``), as plain values."""
        m, d, cm = self.model, self.data, self.cell_model
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, cm.tcp_site)
        jac = np.vstack([self._jacp[:, cm.dof_adr], self._jacr[:, cm.dof_adr]])
        force, torque = self.arm_wrench_model.step(jac, self._force_world, self._read_dq(), self.period_s)
        if not (np.isfinite(force).all() and np.isfinite(torque).all()):
            return None
        normal = float(self._normal @ force)
        return force.tolist(), torque.tolist(), normal

    def _delayed(self, samples: np.ndarray) -> np.ndarray:
        """``samples`` through the audio chain's fixed delay (the same number out as in)."""
        if self._audio_pending is None:
            return samples
        chain = np.concatenate((self._audio_pending, samples))
        self._audio_pending = chain[samples.size:]
        return chain[:samples.size]

    def _sample_index(self, tick: int) -> int:
        """S(i): the audio clock's samples up to tick i (its rate is fs (1 + skew) in robot time)."""
        return int(math.floor(tick * self.sample_rate_hz * (1.0 + self.audio_skew) / self.control_rate_hz + 1e-9))

    def _update_wrench_basis(self) -> None:
        """Flange-frame wrenches of a unit normal force and a unit friction force at the TCP."""
        r = self._flange_xmat.tolist()  # row-major world <- flange
        # The disc spins about +tool z; its rim moves along +tool y at the contact, so friction
        # on the disc points along -tool y (tool axes = flange axes).
        self._friction_dir_world = (-r[1], -r[4], -r[7])
        n0, n1, n2 = self._normal_list
        f_n = (r[0] * n0 + r[3] * n1 + r[6] * n2, r[1] * n0 + r[4] * n1 + r[7] * n2,
               r[2] * n0 + r[5] * n1 + r[8] * n2)  # the world normal in flange coordinates
        self._normal_in_flange = f_n
        p0, p1, p2 = self._tcp_in_flange_list
        self._wrench_n = (f_n[0], f_n[1], f_n[2], p1 * f_n[2] - p2 * f_n[1],
                          p2 * f_n[0] - p0 * f_n[2], p0 * f_n[1] - p1 * f_n[0])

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
        proc = self.process
        tick = self.tick
        if self.has_ft:
            reading = self.ft_sensor.read(self._wrench_n, self._wrench_t, self._flange_xmat)
            a0, a1, a2 = self._normal_in_flange
            ft = (reading, a0 * reading[0] + a1 * reading[1] + a2 * reading[2])
        else:
            ft = None
        return Observation(
            tick, tick * self.period_s,
            (self._read_q(), self._read_dq(), self._tcp, self._tcp_xmat.tolist()),
            ft,
            (start_sample / self.sample_rate_hz, self.sample_rate_hz, start_sample, samples),
            (proc.omega, proc.mu, proc.sharpness, proc.fn, proc.ft, proc.in_contact,
             proc.removed_volume_mm3, self._depth_x0_m, self._depth_dx_m, proc.supply_ratio,
             proc.winding_temperature_c, proc.radius_m, proc.wear_flat_fraction, proc.loading,
             proc.specific_energy_j_m3 / 1e9, proc.contact_fraction),
            proc.share_depth(),  # copy-on-write: converted to mm when the truth is built
            self._arm_estimate() if self.has_arm_wrench else None)


def _list_reader(values: np.ndarray, index: np.ndarray):
    """A function returning ``values[index]`` as a list of floats. When ``index`` is a run of
    consecutive addresses (the UR5's joints are) it is a view's ``tolist``: one call per tick."""
    lo = int(index[0])
    if np.array_equal(index, np.arange(lo, lo + index.size)):
        return values[lo:lo + index.size].tolist
    index = index.copy()
    return lambda: values[index].tolist()
