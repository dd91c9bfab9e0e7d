"""The controller core: phases, jobs and safety around the hybrid law. No Zenoh.

Feed it with :meth:`Controller.update_robot_state`, :meth:`update_feedback` and (for the
metrics) :meth:`update_measured_force`, then call :meth:`step` once per control period; it
returns the joint velocity command for the next period. Times are seconds on one clock (the
simulation time ``tick / f_c`` in lock-step, monotonic time in real time).

Safety is checked on every step whatever a job asked for:

* normal force (feedback or measured) above ``force_limit_n - force_trip_margin_n`` -> retract,
  job failed (the margin covers the stopping distance, so the true force stays below the limit);
* feedback or robot state older than ``watchdog_periods`` periods -> retract (open loop on the
  last known Jacobian if the robot state is what is missing), job failed;
* non-finite or malformed inputs are rejected (counted) and so look missing to the watchdog;
* TCP outside the workspace box or deeper than ``max_depth_m`` -> retract; joints near their
  limits -> stop;
* a feedback sample older than the current period is never acted upon (the admittance holds);
* channels independent of the F/T sensor: the arm's own TCP force estimate above
  ``arm_force_limit_n``, or above the feedback by ``arm_disagreement_n`` once the approach
  starts; the tool's rotation frequency (the PSD's dominant peak) below ``stall_speed_ratio`` of
  its free speed; clipped audio under acoustic feedback -> retract, job failed.

The F/T normal force (the measured force, and the feedback when it is ``ft``) and the arm's
force estimate are biased in software at each pass start, out of contact, on the mean of their
readings over the last ``ft_bias_window_s`` (:meth:`Controller._tare_ft`).
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from afrg_shared.cell import GRINDING_ROTATION, SURFACE_NORMAL
from afrg_shared.messages import JobRequest, JobStatus
from afrg_shared.spectrum import peak_frequency, peak_to_floor

from .config import ControllerSettings
from .jobs import JobPlan, JobRefused, Pass, plan_job
from .kinematics import TcpKinematics
from .law import NORMAL_FORCE, NORMAL_POSITION, NORMAL_VELOCITY, HybridLaw
from .metrics import aggregate, force_metrics

IDLE, TRANSIT, APPROACH, CONTACT, GRIND, RETRACT = "idle", "transit", "approach", "contact", "grind", "retract"
#: JobStatus.state reported for each phase (the message has no separate transit state).
PHASE_STATE = {IDLE: "idle", TRANSIT: "approach", APPROACH: "approach", CONTACT: "contact",
               GRIND: "grind", RETRACT: "retract"}
FINAL_STATES = ("done", "failed", "refused", "stopped")
MAX_KEPT_RESULTS = 100
MAX_PASS_METRICS = 40  # per-pass entries in a result (JobStatus.metrics holds <= 256)


@dataclass
class StepOutput:
    dq_rad_s: np.ndarray
    safe_stop: bool
    phase: str
    tcp_velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ref_pos_m: np.ndarray | None = None  # reference TCP position of this period (None: none)


@dataclass
class _Sample:
    t_s: float = -math.inf
    value: float = math.nan


@dataclass
class _ToolSample:
    """What the controller reads from one PSD frame."""

    t_s: float = -math.inf
    hz: float = math.nan  # the dominant peak's frequency
    peak_to_floor: float = 1.0
    clipped_fraction: float = 0.0


def _window_mean(history, t_s: float, window_s: float) -> float | None:
    """Mean of the readings of ``history`` ((t, value) pairs) stamped in ``(t_s - window_s, t_s]``,
    else the newest one up to ``t_s``; None if there is none."""
    upto = [(t, f) for t, f in history if t <= t_s]
    window = [f for t, f in upto if t > t_s - window_s] or [f for _, f in upto[-1:]]
    return math.fsum(window) / len(window) if window else None


@dataclass
class _PassLog:
    t_s: list = field(default_factory=list)
    feedback_n: list = field(default_factory=list)
    measured_n: list = field(default_factory=list)


class Controller:
    """Hybrid force/position controller with a job runner and its safety layer."""

    def __init__(self, settings: ControllerSettings, control_rate_hz: float, *, realtime: bool = False) -> None:
        self.settings = settings
        self.realtime = realtime
        self.dt = 1.0 / float(control_rate_hz)
        self.geometry = settings.geometry
        self.kin = TcpKinematics(settings.geometry, settings.kinematics())
        #: why every job is refused: the robot's TCP disagrees with this arm's kinematics ("" = it agrees)
        self.kinematics_mismatch = ""
        self.law = HybridLaw(settings, SURFACE_NORMAL, self.dt)
        self.normal = self.law.normal
        self.ref_rot = GRINDING_ROTATION
        # lock-step ages are exact multiples of the period; real-time arrivals jitter, and a
        # sample may be used for more than one period (zero-order hold)
        if realtime:
            self._stale_after_s = settings.realtime_watchdog_periods * self.dt
            self._fresh_within_s = 2.5 * self.dt
        else:
            self._stale_after_s = (settings.watchdog_periods - 0.5) * self.dt
            self._fresh_within_s = 1.5 * self.dt
        g = settings.geometry
        self.top_z = g.workpiece_top_z_m
        self.edge_x0 = g.workpiece_start_x_m
        self.edge_y = g.workpiece_y_m
        # workspace box of the TCP (world)
        self.ws_lo = np.array([g.workpiece_start_x_m - settings.workspace_edge_margin_m,
                               g.workpiece_y_m - settings.workspace_lateral_m,
                               g.workpiece_top_z_m - settings.max_depth_m])
        self.ws_hi = np.array([g.workpiece_start_x_m + g.workpiece_length_m + settings.workspace_edge_margin_m,
                               g.workpiece_y_m + settings.workspace_lateral_m,
                               g.workpiece_top_z_m + settings.workspace_height_m])
        self._ws_lo, self._ws_hi = self.ws_lo.tolist(), self.ws_hi.tolist()
        margin = settings.joint_limit_margin_rad
        self._q_lo = (self.kin.lower_limit_rad + margin).tolist()
        self._q_hi = (self.kin.upper_limit_rad - margin).tolist()
        self.counters = {"rejected_robot_state": 0, "rejected_feedback": 0, "rejected_measured": 0,
                         "rejected_arm": 0, "rejected_psd": 0, "rejected_disc": 0, "safety_retracts": 0, "steps": 0}
        self._q = None
        self._dq = None
        self._robot_t = -math.inf
        self._feedback = _Sample()
        self._feedback_new = False
        self._measured = _Sample()
        #: why the feedback source marked its samples since the last valid one invalid ("" if none)
        self.last_invalid_feedback_reason = ""
        #: recent F/T readings (t_s, N) for the bias; bounded by count, trimmed by time at use
        self._measured_history: deque[tuple[float, float]] = deque(maxlen=4096)
        #: software bias of the F/T normal force (N), taken at each pass start (see _tare_ft)
        self.ft_bias_n = 0.0
        self._arm = _Sample()
        self._arm_history: deque[tuple[float, float]] = deque(maxlen=4096)
        #: software bias of the arm's force estimate (N), taken with the F/T's
        self.arm_bias_n = 0.0
        self._tool = _ToolSample()
        #: the tool's measured free speed (Hz) for the stall check; None: tool_free_speed_hz
        self.free_speed_hz: float | None = None
        #: the disc-life tracker's latest state (update_disc): feedback scale under regulate = force
        self.disc_force_scale = 1.0
        self.disc_replace = False
        self.disc_life_used = 0.0
        self._events: list[JobStatus] = []
        self._results: OrderedDict[str, JobStatus] = OrderedDict()
        self._seq = 0
        self._job_counter = 0
        self._reset_job()

    # ================================================================ inputs

    def update_robot_state(self, t_s: float, q_rad, dq_rad_s=None, tcp_pos_m=None) -> bool:
        """Latest joint state; returns False (and counts) if it is malformed or not finite.

        ``tcp_pos_m``, the TCP position the robot reports (``RobotState.tcp_pos_m``: robot_ur's
        and robot_sim's own kinematics), is checked against this arm's forward kinematics; beyond
        ``kinematics_check_tolerance_m`` the controller refuses every job from then on
        (:attr:`kinematics_mismatch`): the two disagree on the arm.
        """
        try:
            q = np.asarray(q_rad, dtype=float).reshape(6)
            dq = np.zeros(6) if dq_rad_s is None else np.asarray(dq_rad_s, dtype=float).reshape(6)
        except (TypeError, ValueError):
            self.counters["rejected_robot_state"] += 1
            return False
        total = float(q.sum() + dq.sum())  # NaN/Inf survive the sum: one check instead of twelve
        if not (math.isfinite(total) and math.isfinite(t_s)):
            self.counters["rejected_robot_state"] += 1
            return False
        self._q, self._dq, self._robot_t = q, dq, float(t_s)
        tol = self.settings.kinematics_check_tolerance_m
        if tcp_pos_m is not None and tol > 0.0 and not self.kinematics_mismatch:
            pos, _ = self.kin.tcp_pose(q)
            off = float(np.linalg.norm(np.asarray(tcp_pos_m, dtype=float).reshape(3) - pos))
            if off > tol:  # NaN passes: a robot that reports no TCP is not judged
                self.kinematics_mismatch = (
                    f"the robot reports its TCP {off * 1e3:.1f} mm from where controller.robot_model = "
                    f"{self.settings.robot_model!r} (and its dh_* values) puts it: the robot driver runs another "
                    "arm model (robot_ur.arm.robot_model); set the same model and DH values in both")
        return True

    def update_feedback(self, t_s: float, force_n: float, valid: bool = True, reason: str = "") -> bool:
        """Latest normal-force feedback; an invalid or non-finite sample is rejected. ``reason``:
        why the source marked it invalid (an estimate's ``confidence_reason``), kept for the
        refusal and fault texts."""
        try:
            f = float(force_n)
        except (TypeError, ValueError):
            f = math.nan
        if not valid or not math.isfinite(f) or not math.isfinite(t_s):
            self.counters["rejected_feedback"] += 1
            if not valid and reason:
                self.last_invalid_feedback_reason = reason
            return False
        self._feedback = _Sample(float(t_s), f)
        self._feedback_new = True
        self.last_invalid_feedback_reason = ""  # it explains only samples newer than the last valid one
        return True

    def update_measured_force(self, t_s: float, force_n: float) -> bool:
        """F/T normal force used for the job metrics (and for the hard limit)."""
        sample = self._reading(t_s, force_n, "rejected_measured", self._measured_history)
        if sample is None:
            return False
        self._measured = sample
        return True

    def update_arm_force(self, t_s: float, normal_force_n: float) -> bool:
        """The arm's own estimate of the normal force at the TCP (``ArmWrench.normal_force_n``)."""
        sample = self._reading(t_s, normal_force_n, "rejected_arm", self._arm_history)
        if sample is None:
            return False
        self._arm = sample
        return True

    def _reading(self, t_s: float, value, counter: str, history: deque) -> _Sample | None:
        """A finite force reading as a sample, kept in ``history`` for the pass-start bias; None
        (and counted under ``counter``) if it or its time is not a finite number."""
        try:
            f = float(value)
        except (TypeError, ValueError):
            f = math.nan
        if not math.isfinite(f) or not math.isfinite(t_s):
            self.counters[counter] += 1
            return None
        if history and history[-1][0] == t_s:
            history.pop()  # a later reading for the same instant supersedes
        history.append((float(t_s), f))
        return _Sample(float(t_s), f)

    def update_psd(self, t_s: float, psd, f_start_hz: float, df_hz: float, clipped_fraction: float = 0.0) -> bool:
        """One PSD frame of the tool's sound: its rotation peak (stall check) and how much of its
        audio clipped (acoustic feedback)."""
        try:
            p = np.asarray(psd, dtype=float).reshape(-1)
            ok = p.size >= 3 and math.isfinite(float(p.sum())) and math.isfinite(t_s)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            self.counters["rejected_psd"] += 1
            return False
        self._tool = _ToolSample(float(t_s), peak_frequency(p, f_start_hz, df_hz), peak_to_floor(p),
                                 float(clipped_fraction))
        return True

    def update_free_speed(self, hz: float, applied: bool = False) -> None:
        """The tool's measured free speed (``FreeSpeed``); when the frames are encoded relative to
        it (``applied``) their peaks are in the nominal tool's terms, so the nominal one counts."""
        self.free_speed_hz = None if applied or not (math.isfinite(hz) and hz > 0) else float(hz)

    def update_disc(self, t_s: float, mu_predicted: float, mu_new: float, replace: bool = False,
                    life_used: float = 0.0) -> None:
        """The disc-life tracker's state (``DiscState`` on tool/disc). Under ``regulate = "force"``
        acoustic/baseline feedback is scaled by ``mu_new / mu_predicted`` (clipped to
        ``regulate_max_scale``): the estimate reads the tool's load ``mu F_n``, so a duller disc
        reads low. The replace flag's rise is announced once as a job event ("replace disc")."""
        if not (math.isfinite(mu_predicted) and math.isfinite(mu_new) and mu_predicted > 0 and mu_new > 0):
            self.counters["rejected_disc"] += 1
            return
        m = self.settings.regulate_max_scale
        self.disc_force_scale = min(m, max(1.0 / m, mu_new / mu_predicted))
        self.disc_life_used = float(life_used)
        if replace and not self.disc_replace:
            job_id = self.job.job_id if self.job is not None else ""
            state = PHASE_STATE[self.phase] if self.job is not None else "idle"
            self._events.append(self._status(job_id, state, t_s, reason=f"replace disc: life used {life_used:.2f}",
                                             metrics={"disc_life_used": float(life_used), "disc_replace": 1.0,
                                                      "disc_mu_predicted": float(mu_predicted)}))
        self.disc_replace = bool(replace)

    # ================================================================ job API

    def start_job(self, request: JobRequest, t_s: float) -> JobStatus:
        """Validate and start a job; a refusal leaves the arm as it is."""
        job_id = request.job_id or self._new_job_id()
        if self.kinematics_mismatch:
            return self._refuse(job_id, t_s, self.kinematics_mismatch)
        if self.job is not None:
            return self._refuse(job_id, t_s, f"busy with job {self.job.job_id!r} ({self.phase}); stop it first")
        try:
            plan = plan_job(request, self.settings, job_id)
        except JobRefused as exc:
            return self._refuse(job_id, t_s, str(exc))
        if self._q is None or t_s - self._robot_t > self._stale_after_s:
            return self._refuse(job_id, t_s, "no current robot state: is the robot (or simulator) running?")
        if t_s - self._feedback.t_s > self._stale_after_s:
            why = self.last_invalid_feedback_reason
            return self._refuse(job_id, t_s, f"no current force feedback ({self.settings.feedback}): "
                                + (f"its source marks it invalid: {why}" if why else "is its source running?"))
        pos, _ = self.kin.tcp_pose(self._q)
        if not self._inside_workspace(pos):
            return self._refuse(job_id, t_s, f"the TCP at {np.round(pos, 4).tolist()} m is outside the "
                                             "workspace; move the arm to the home pose first")
        self._reset_job()
        self.job = plan
        self.job_started_t = t_s
        self.law.reset()
        self._begin_pass(0, t_s)
        return self._status(self.job.job_id, PHASE_STATE[self.phase], t_s, reason=self._pass.label)

    def stop_job(self, job_id: str, t_s: float) -> JobStatus:
        """Stop the running job (retract first); stopping nothing answers with the status."""
        if self.job is None or (job_id and job_id != self.job.job_id):
            return self.job_status(job_id, t_s)
        self.stop_requested = True
        if self.phase != RETRACT:
            self._enter(RETRACT, t_s)
        return self._status(self.job.job_id, PHASE_STATE[self.phase], t_s, reason="stop requested")

    def job_status(self, job_id: str, t_s: float) -> JobStatus:
        """Status of ``job_id`` (the running job when empty)."""
        if self.job is not None and (not job_id or job_id == self.job.job_id):
            return self._status(self.job.job_id, PHASE_STATE[self.phase], t_s, progress=self._progress(t_s))
        if job_id in self._results:
            return self._results[job_id]
        if not job_id:
            last = next(reversed(self._results.values()), None) if self._results else None
            return last if last is not None else self._status("", "idle", t_s)
        return self._status(job_id, "idle", t_s, reason=f"unknown job {job_id!r}")

    def handle_request(self, request: JobRequest, t_s: float) -> JobStatus:
        if request.action == "start":
            return self.start_job(request, t_s)
        if request.action == "stop":
            return self.stop_job(request.job_id, t_s)
        return self.job_status(request.job_id, t_s)

    def abort(self, t_s: float, reason: str) -> None:
        """End the running job as failed without any further motion (after an internal error)."""
        if self.job is not None:
            self.fault, self.fault_reason = True, reason
            self._finish(t_s)
        self.law.reset()

    def drain_events(self) -> list[JobStatus]:
        """JobStatus events (phase changes, progress, results) since the last call."""
        events, self._events = self._events, []
        return events

    @property
    def busy(self) -> bool:
        return self.job is not None

    # ================================================================ the step

    def step(self, t_s: float) -> StepOutput:
        """Compute the command for the period starting at ``t_s``."""
        self.counters["steps"] += 1
        if self.job is None:
            self.law.reset()
            return StepOutput(np.zeros(6), False, IDLE)
        s = self.settings
        robot_fresh = self._q is not None and t_s - self._robot_t <= self._stale_after_s
        # act only on a sample that arrived since the last period and is at most ~1 period old
        feedback_fresh = ((self._feedback_new or self.realtime)
                          and t_s - self._feedback.t_s < self._fresh_within_s)
        self._feedback_new = False
        feedback_stale = t_s - self._feedback.t_s > self._stale_after_s
        feedback = self._feedback.value if feedback_fresh else None
        unscaled = feedback  # the hard limit also sees it: a scale below 1 must not hide a high reading
        if feedback is not None and s.regulate == "force" and s.feedback != "ft":
            feedback *= self.disc_force_scale
        measured = self._measured.value if t_s - self._measured.t_s <= self._stale_after_s else None
        if measured is not None:
            measured -= self.ft_bias_n
        if feedback is not None and s.feedback == "ft":
            feedback -= self.ft_bias_n

        if not robot_fresh:
            return self._open_loop_retract(t_s)
        self._open_loop_travel_m = 0.0
        pos, rot, jac = self.kin.update(self._q)

        # --- safety, in order of severity
        if self.phase != RETRACT or not self.fault:
            peak = max(f for f in (feedback if feedback is not None else -math.inf,
                                   unscaled if unscaled is not None and s.feedback != "ft" else -math.inf,
                                   measured if measured is not None else -math.inf))
            if peak > s.force_limit_n - s.force_trip_margin_n:
                self._fault(t_s, f"normal force {peak:.2f} N reached the hard limit {s.force_limit_n:g} N "
                                 f"(trip margin {s.force_trip_margin_n:g} N)")
            elif (why := self._independent_channels(t_s, feedback)) and self.phase != RETRACT:
                self._fault(t_s, why)
            elif feedback_stale and self.phase != RETRACT:
                age = (t_s - self._feedback.t_s) / self.dt
                why = self.last_invalid_feedback_reason
                self._fault(t_s, f"force feedback ({s.feedback}) is stale"
                                 + (f" ({age:.0f} periods old)" if math.isfinite(age) else "")
                                 + (f"; last invalid sample: {why}" if why else ""))
            elif not self._inside_workspace(pos) and self.phase != RETRACT:
                self._fault(t_s, f"TCP {np.round(pos, 4).tolist()} m left the workspace "
                                 f"{np.round(self.ws_lo, 4).tolist()}..{np.round(self.ws_hi, 4).tolist()}")
        if self._near_joint_limit(self._q):
            self._fault(t_s, "a joint is at its position limit: stopped")
            self._finish(t_s)
            return StepOutput(self.law.brake(), True, IDLE)

        # --- phases
        ref_vel = np.zeros(3)
        normal_mode, normal_speed, force_error = NORMAL_POSITION, 0.0, None
        ref_pos = self.ref_pos
        p = self._pass
        if self.phase == TRANSIT:
            to_target = self.transit_target - self.ref_pos
            dist = float(np.linalg.norm(to_target))
            step_len = s.transit_speed_m_s * self.dt
            if dist > step_len:
                ref_vel = to_target / dist * s.transit_speed_m_s
                self.ref_pos = self.ref_pos + to_target / dist * step_len
            else:
                self.ref_pos = self.transit_target.copy()
                if np.linalg.norm(self.transit_target - pos) < 5e-4:
                    self._enter(APPROACH, t_s)
            ref_pos = self.ref_pos
        if self.phase == APPROACH:
            normal_mode = NORMAL_VELOCITY
            height = float(self.normal @ pos) - self.top_z
            normal_speed = -(s.approach_fast_speed_m_s if height > s.approach_slow_distance_m
                             else s.approach_speed_m_s)
            if feedback is not None:
                above = feedback >= s.contact_threshold_n and height <= s.approach_slow_distance_m
                self._contact_count = self._contact_count + 1 if above else 0
            if self._contact_count >= s.contact_confirm_periods:
                self.law.reset_force_control(-self._last_normal_speed)
                self.contact_t = t_s
                self._enter(CONTACT, t_s)
            elif height < -s.max_depth_m + 1e-4:
                self._fault(t_s, f"no contact down to {s.max_depth_m * 1e3:g} mm below the top")
        if self.phase in (CONTACT, GRIND):
            normal_mode = NORMAL_FORCE
            force_error = None if feedback is None else self._target_now(t_s) - feedback
            self._log_sample(t_s, feedback, measured)
            if self.phase == CONTACT:
                settled = force_error is not None and abs(force_error) <= s.settle_band_n
                if settled or t_s - self.contact_t >= s.contact_settle_max_s:
                    self.grind_t = t_s
                    self._enter(GRIND, t_s)
            if self.phase == GRIND:
                if p.feed_rate_m_s > 0.0:
                    x = min(p.start_m + p.feed_rate_m_s * (t_s - self.grind_t), p.end_m)
                    self.ref_pos = self._edge_point(x, float(self.normal @ pos))
                    ref_vel = np.array([p.feed_rate_m_s, 0.0, 0.0]) if x < p.end_m else ref_vel
                    done = x >= p.end_m
                else:
                    done = t_s - self.contact_t >= p.contact_s - 1e-9
                ref_pos = self.ref_pos
                if done:
                    self._end_pass_metrics(t_s)
                    self._enter(RETRACT, t_s)
                    normal_mode, force_error = NORMAL_VELOCITY, None
        if self.phase == RETRACT:
            normal_mode = NORMAL_VELOCITY
            normal_speed = s.retract_speed_m_s
            ref_vel = np.zeros(3)
            ref_pos = self.ref_pos
            height = float(self.normal @ pos) - self.top_z
            if height >= s.safe_height_m or float(self.normal @ pos) >= self.ws_hi[2]:
                normal_speed = 0.0
                self._after_retract(t_s)
                if self.job is None:
                    return StepOutput(self.law.brake(), False, IDLE)
                ref_pos = self.ref_pos
                normal_mode = NORMAL_POSITION
        out = self.law.command(tcp_pos_m=pos, tcp_rot=rot, jacobian=jac, ref_pos_m=ref_pos, ref_vel_m_s=ref_vel,
                               ref_rot=self.ref_rot, normal_mode=normal_mode, force_error_n=force_error,
                               normal_speed_m_s=normal_speed)
        self._last_normal_speed = float(self.normal @ out.tcp_velocity_m_s)
        self._maybe_progress(t_s)
        return StepOutput(out.dq_rad_s, False, self.phase, out.tcp_velocity_m_s, np.array(ref_pos))

    # ================================================================ internals

    def _target_now(self, t_s: float) -> float:
        """The force target of this period: the pass's, or on its ramp from the contact threshold."""
        target = self.job.target_of(self._pass)
        ramp_s = self.job.ramp_of(self._pass)
        if ramp_s <= 0.0:
            return target
        start = min(self.settings.contact_threshold_n, target)
        share = min(1.0, max(0.0, t_s - self.contact_t) / ramp_s)
        return start + (target - start) * share

    def _reset_job(self) -> None:
        self.job: JobPlan | None = None
        self.phase = IDLE
        self.pass_index = 0
        self._pass: Pass | None = None
        self.fault = False
        self.fault_reason = ""
        self.stop_requested = False
        self.ref_pos = np.zeros(3)
        self.transit_target = np.zeros(3)
        self.contact_t = math.nan
        self.grind_t = math.nan
        self.job_started_t = math.nan
        self._last_normal_speed = 0.0
        self._contact_count = 0
        self._last_progress_t = -math.inf
        self._open_loop_travel_m = 0.0
        self._pass_log = _PassLog()
        self._pass_metrics: list[dict] = []
        self._pass_metrics_feedback: list[dict] = []
        self._grind_done_s = 0.0

    def _new_job_id(self) -> str:
        self._job_counter += 1
        return f"job-{self._job_counter}"

    def _edge_point(self, edge_m: float, z: float) -> np.ndarray:
        return np.array([self.edge_x0 + edge_m, self.edge_y, z])

    def _tare_ft(self, t_s: float, pos: np.ndarray) -> None:
        """Bias the F/T normal force, as a lab biases the sensor before each job: at every pass
        start (the job's, and after each retract to the safe height), when the TCP is above the
        work by more than the approach's slow distance (out of contact), on the mean of the
        readings stamped within ``ft_bias_window_s`` up to ``t_s`` (one reading would carry its
        noise into every pass as a constant error). So the offset's drift and the tool-weight
        error since the last bias do not reach the force loop, the contact detection, the limit
        or the metrics. Elsewhere (or with no current reading) the previous bias stays.

        Only readings stamped up to ``t_s`` count: a job request arrives between steps, when a
        reading of the next period may already be in on the stack and not in process."""
        s = self.settings
        if float(self.normal @ pos) - self.top_z <= s.approach_slow_distance_m:
            return
        if t_s - self._arm.t_s <= self._stale_after_s:
            bias = _window_mean(self._arm_history, t_s, s.ft_bias_window_s)
            if bias is not None:
                self.arm_bias_n = bias
        if t_s - self._measured.t_s <= self._stale_after_s:
            bias = _window_mean(self._measured_history, t_s, s.ft_bias_window_s)
            if bias is not None:
                self.ft_bias_n = bias
        elif s.feedback == "ft" and t_s - self._feedback.t_s <= self._stale_after_s:
            self.ft_bias_n = self._feedback.value

    def _independent_channels(self, t_s: float, feedback: float | None) -> str:
        """Why the channels that do not need the F/T sensor trip now ("" if they do not): the
        arm's force estimate, the tool's rotation, clipped audio (docs/controller.md)."""
        s = self.settings
        if t_s - self._arm.t_s <= self._stale_after_s:
            arm = self._arm.value - self.arm_bias_n
            if arm > s.arm_force_limit_n:
                return (f"the arm's TCP force estimate {arm:.1f} N exceeds controller.arm_force_limit_n "
                        f"{s.arm_force_limit_n:g} N")
            if (s.arm_disagreement_n > 0.0 and feedback is not None and self.phase in (APPROACH, CONTACT, GRIND)
                    and arm - feedback > s.arm_disagreement_n):
                return (f"the arm's TCP force estimate {arm:.1f} N exceeds the {s.feedback} feedback "
                        f"{feedback:.1f} N by more than controller.arm_disagreement_n {s.arm_disagreement_n:g} N: "
                        "the feedback does not see the load (a speed-controlled tool? a wrong model?)")
        tool = self._tool
        if t_s - tool.t_s <= self._stale_after_s:
            free = self.free_speed_hz or s.tool_free_speed_hz
            if (s.stall_speed_ratio > 0.0 and tool.peak_to_floor >= s.stall_min_peak_to_floor
                    and tool.hz < s.stall_speed_ratio * free):
                return (f"the tool turns at {tool.hz:.0f} Hz, {100.0 * tool.hz / free:.0f} % of its free speed "
                        f"{free:.0f} Hz (below controller.stall_speed_ratio {s.stall_speed_ratio:g}): overloaded, "
                        "on its way to the stall")
            if (s.feedback != "ft" and self.phase in (APPROACH, CONTACT, GRIND)
                    and tool.clipped_fraction > s.clip_trip_fraction):
                return (f"the microphone clips: {100.0 * tool.clipped_fraction:.1f} % of the samples at full scale "
                        f"(above controller.clip_trip_fraction {s.clip_trip_fraction:g}); the spectrum is not the "
                        "tool's")
        return ""

    def _begin_pass(self, index: int, t_s: float) -> None:
        self.pass_index = index
        self._pass = self.job.passes[index]
        pos, _ = self.kin.tcp_pose(self._q)
        self._tare_ft(t_s, pos)
        self.ref_pos = pos.copy()
        self.transit_target = self._edge_point(self._pass.start_m, self.top_z + self.settings.safe_height_m)
        self._pass_log = _PassLog()
        self.contact_t = math.nan
        self._contact_count = 0
        self.law.reset()
        self._enter(TRANSIT, t_s)

    def _after_retract(self, t_s: float) -> None:
        """The tool is back at the safe height: next pass, or the job's end."""
        if self.fault or self.stop_requested or self.pass_index + 1 >= len(self.job.passes):
            self._finish(t_s)
            return
        self._grind_done_s += self._pass.grind_s
        self._begin_pass(self.pass_index + 1, t_s)

    def _enter(self, phase: str, t_s: float) -> None:
        if phase == RETRACT:
            pos, _ = self.kin.tcp_pose(self._q)
            self.ref_pos = pos.copy()  # hold x, y where the retract starts
            self.law.reset_force_control(0.0)
        self.phase = phase
        if self.job is not None:
            reason = self.fault_reason if (phase == RETRACT and self.fault) else self._pass.label
            self._events.append(self._status(self.job.job_id, PHASE_STATE[phase], t_s, reason=reason,
                                             progress=self._progress(t_s)))

    def _fault(self, t_s: float, reason: str) -> None:
        if self.fault:
            return
        self.fault = True
        self.fault_reason = reason
        self.counters["safety_retracts"] += 1
        if self.phase in (CONTACT, GRIND):
            self._end_pass_metrics(t_s)
        self._enter(RETRACT, t_s)

    def _open_loop_retract(self, t_s: float) -> StepOutput:
        """No current robot state: back off along the normal on the last known Jacobian."""
        s = self.settings
        if not self.fault:
            age = t_s - self._robot_t
            self._fault_without_state(t_s, f"robot state is stale ({age / self.dt:.0f} periods old)")
        if self._q is None or self._open_loop_travel_m >= s.safe_height_m:
            return StepOutput(self.law.brake(), True, self.phase)
        _, _, jac = self.kin.update(self._q)
        twist = np.concatenate((self.normal * s.retract_speed_m_s, np.zeros(3)))
        dq, _ = self.law.resolve(jac, twist)
        self._open_loop_travel_m += s.retract_speed_m_s * self.dt
        if self._open_loop_travel_m >= s.safe_height_m:
            self._finish(t_s)
        return StepOutput(dq, False, RETRACT, twist[:3])

    def _fault_without_state(self, t_s: float, reason: str) -> None:
        self.fault = True
        self.fault_reason = reason
        self.counters["safety_retracts"] += 1
        if self.phase in (CONTACT, GRIND):
            self._end_pass_metrics(t_s)
        self.phase = RETRACT
        self._events.append(self._status(self.job.job_id, "retract", t_s, reason=reason,
                                         progress=self._progress(t_s)))

    def _finish(self, t_s: float) -> None:
        if self.job is None:
            return
        if self.fault:
            state, reason = "failed", self.fault_reason
        elif self.stop_requested:
            state, reason = "stopped", "stopped on request"
        else:
            state, reason = "done", f"{len(self.job.passes)} pass(es) completed"
            self._grind_done_s = self.job.total_grind_s
        status = self._status(self.job.job_id, state, t_s, reason=reason, progress=self._progress(t_s),
                              metrics=self._result_metrics())
        self._remember(status)
        self._events.append(status)
        self._reset_job()

    def _refuse(self, job_id: str, t_s: float, reason: str) -> JobStatus:
        status = self._status(job_id, "refused", t_s, reason=reason)
        if self.job is None or job_id != self.job.job_id:
            self._remember(status)
        self._events.append(status)
        return status

    def _remember(self, status: JobStatus) -> None:
        self._results[status.job_id] = status
        self._results.move_to_end(status.job_id)
        while len(self._results) > MAX_KEPT_RESULTS:
            self._results.popitem(last=False)

    def _status(self, job_id: str, state: str, t_s: float, *, reason: str = "", progress: float = 0.0,
                metrics: dict | None = None) -> JobStatus:
        self._seq += 1
        metrics = dict(metrics or {})
        if self.job is not None and job_id == self.job.job_id:
            # every event of a job names its set point: a recorder or a viewer that joins late,
            # or never saw the request, still labels the pass (afrg dataset record, telemetry)
            current = self._pass if self._pass is not None else self.job.passes[0]
            metrics.setdefault("target_force_n", float(self.job.target_of(current)))
            metrics.setdefault("ramp_s", float(self.job.ramp_of(current)))
        return JobStatus(seq=self._seq, t=max(0.0, float(t_s)), job_id=job_id, state=state, reason=reason[:1024],
                         progress=float(min(max(progress, 0.0), 1.0)), metrics=metrics)

    def _progress(self, t_s: float) -> float:
        if self.job is None or self.job.total_grind_s <= 0.0:
            return 0.0
        done = self._grind_done_s
        if self.phase == GRIND and self._pass is not None:
            if self._pass.feed_rate_m_s > 0.0:
                done += min(t_s - self.grind_t, self._pass.grind_s)
            else:
                done += min(t_s - self.contact_t, self._pass.grind_s)
        return done / self.job.total_grind_s

    def _maybe_progress(self, t_s: float) -> None:
        if self.job is not None and t_s - self._last_progress_t >= self.settings.progress_period_s:
            self._last_progress_t = t_s
            self._events.append(self._status(self.job.job_id, PHASE_STATE[self.phase], t_s,
                                             progress=self._progress(t_s), reason=self._pass.label))

    def _log_sample(self, t_s: float, feedback: float | None, measured: float | None) -> None:
        log = self._pass_log
        log.t_s.append(t_s - self.contact_t)
        log.feedback_n.append(math.nan if feedback is None else feedback)
        log.measured_n.append(math.nan if measured is None else measured)

    def _end_pass_metrics(self, t_s: float) -> None:
        log = self._pass_log
        if not log.t_s:
            return
        t = np.array(log.t_s)
        target = self.job.target_of(self._pass)
        settle = self.settings.metrics_settle_s + self.job.ramp_of(self._pass)  # steady state: after the ramp
        for values, sink in ((log.measured_n, self._pass_metrics), (log.feedback_n, self._pass_metrics_feedback)):
            f = np.array(values)
            ok = np.isfinite(f)
            if ok.sum() >= 2:
                sink.append(force_metrics(t[ok], f[ok], target, settle))
        self._pass_log = _PassLog()

    def _result_metrics(self) -> dict[str, float]:
        """Metrics on the measured (F/T) force, else on the feedback; ``feedback_*`` always."""
        evaluated = self._pass_metrics or self._pass_metrics_feedback
        out = dict(aggregate(evaluated))
        out["evaluated_on_measured"] = 1.0 if self._pass_metrics else 0.0
        for name, value in aggregate(self._pass_metrics_feedback).items():
            out[f"feedback_{name}"] = value
        for i, m in enumerate(evaluated[:MAX_PASS_METRICS]):
            for name in ("steady_state_error_n", "force_std_n"):
                if math.isfinite(m.get(name, math.nan)):
                    out[f"pass{i}_{name}"] = m[name]
        out["passes"] = float(len(self.job.passes)) if self.job else 0.0
        return {k: float(v) for k, v in out.items() if math.isfinite(v)}

    def _inside_workspace(self, pos: np.ndarray) -> bool:
        return all(lo - 1e-9 <= p <= hi + 1e-9 for p, lo, hi in zip(pos.tolist(), self._ws_lo, self._ws_hi))

    def _near_joint_limit(self, q: np.ndarray) -> bool:
        return not all(lo < x < hi for x, lo, hi in zip(q.tolist(), self._q_lo, self._q_hi))
