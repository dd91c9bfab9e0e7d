"""``afrg controller``: the Zenoh adapter around :class:`afrg_controller.controller.Controller`.

Subscribes to the robot state, the measured wrench, the arm's own wrench estimate, the PSD
frames and the tool's free speed (the safety channels independent of the F/T sensor) and (for
``feedback = acoustic|baseline``) the force estimate; publishes one :class:`JointCommand` per tick on ``robot/command``; serves
job requests on the ``job/control`` queryable (a :class:`JobRequest` in, a :class:`JobStatus`
back) and publishes job events on ``job/events``.

Lock-step (docs/architecture.md): tick ``i`` is answered once ``RobotState(tick=i)`` and the
feedback of tick ``i`` have arrived; if the feedback does not come within
``controller.feedback_wait_s`` the tick is answered anyway and the core sees the feedback as
late (it holds, and the watchdog retracts after ``watchdog_periods``). With
``time.feedback_delay_ticks = 1`` (pipelined lock-step) tick ``i`` waits for the feedback of tick
``i - 1`` instead, and the core gets each feedback sample only once the command of its tick is
out, so command ``i`` uses exactly the feedback of tick ``i - 1`` however fast the estimate
comes. Real time: a loop on the wall clock steps the core every period with the latest inputs,
stamped on arrival.

Zenoh callbacks only store inputs and notify; the control step runs on one worker thread, so a
slow or blocked callback never stalls the loop and the core is never entered concurrently.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from afrg_shared.codec import fit_text
from afrg_shared.messages import (ArmWrench, DiscState, ForceEstimate, FreeSpeed, JobRequest, JobStatus, JointCommand, PsdFrame,
                                  RobotState, Wrench)
from afrg_shared.runtime import Service, configure_logging

from .config import ControllerConfig
from .controller import Controller

SERVICE_NAME = "controller"


#: Lock-step wait per tick for feedback that has gone silent (see _run_lockstep).
STALE_FEEDBACK_WAIT_S = 0.005


class ArrivalGaps:
    """Wall-clock gaps between arrivals of one input (the feedback): in real time the watchdog
    trips on them, so the stats say how close a run came (``max_ms``, ``p99_ms``)."""

    def __init__(self, keep: int = 100_000) -> None:
        self._gaps_s: deque[float] = deque(maxlen=keep)
        self._last: float | None = None

    def arrived(self, now_s: float) -> None:
        if self._last is not None:
            self._gaps_s.append(now_s - self._last)
        self._last = now_s

    def figures(self) -> dict:
        gaps = np.asarray(self._gaps_s) * 1e3
        if not gaps.size:
            return {"count": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
        return {"count": int(gaps.size), "p50_ms": float(np.percentile(gaps, 50)),
                "p99_ms": float(np.percentile(gaps, 99)), "max_ms": float(gaps.max())}


class ControllerNode:
    """Inputs, the worker loop and the job queryable of one controller process."""

    def __init__(self, config: ControllerConfig, service: Service) -> None:
        self.config = config
        self.svc = service
        self.settings = config.controller
        self.rate_hz = config.time.control_rate_hz
        self.lockstep = config.time.mode == "lockstep"
        self.core = Controller(self.settings, self.rate_hz, realtime=not self.lockstep)
        self.lock = threading.Lock()  # guards the core
        self.cond = threading.Condition()  # guards the tick bookkeeping below
        self.robot_tick = -1
        self.robot_state: RobotState | None = None
        self.feedback_tick = -1
        self.answered_tick = -1
        # pipelined lock-step: feedback held back until the command after its tick's
        self.feedback_delay = config.time.feedback_delay_ticks if self.lockstep else 0
        self.held_feedback: dict[int, tuple[float, bool, str]] = {}
        self.feedback_gaps = ArrivalGaps()  # of valid feedback, wall clock, as this process sees it
        self.now_s = 0.0
        self.cmd_seq = 0
        self.estimator_name = self.settings.feedback_estimator
        self.commands = service.loop_publisher(service.keys.robot_command)
        self.events = service.publisher(service.keys.job_events, block=True)
        service.subscribe(service.keys.robot_state, RobotState, self._on_robot_state)
        service.subscribe(service.keys.force_measured, Wrench, self._on_wrench)
        # the safety channels that need no F/T sensor: the arm's force estimate, the tool's sound
        service.subscribe(service.keys.force_arm, ArmWrench, self._on_arm_wrench)
        service.subscribe(service.keys.audio_psd, PsdFrame, self._on_psd)
        service.subscribe(service.keys.tool_free_speed, FreeSpeed, self._on_free_speed)
        service.subscribe(service.keys.tool_disc, DiscState, self._on_disc)  # regulate = force, replace event
        if self.estimator_name is not None:
            service.subscribe(service.keys.force_estimate, ForceEstimate, self._on_estimate)
        service.serve(service.keys.job_control, JobRequest, self._on_job_request, refusal=self._refusal)
        service.add_stats("controller", self._stats)

    # ------------------------------------------------------------------ inputs (Zenoh threads)

    def _stamp(self, tick: int) -> float:
        return tick / self.rate_hz if self.lockstep else time.monotonic()

    def _on_robot_state(self, msg: RobotState) -> None:
        with self.cond:
            if self.lockstep and msg.tick < self.robot_tick:
                self.svc.log.warning("robot tick went back from %d to %d: simulator restarted, resetting",
                                     self.robot_tick, msg.tick)
                with self.lock:
                    self.core = Controller(self.settings, self.rate_hz)
                self.answered_tick = msg.tick - 1
                self.feedback_tick = -1
                self.held_feedback.clear()
            self.robot_tick = msg.tick
            self.robot_state = msg
            with self.lock:
                known = self.core.kinematics_mismatch
                self.core.update_robot_state(self._stamp(msg.tick), msg.q_rad, msg.dq_rad_s, msg.tcp_pos_m)
                if self.core.kinematics_mismatch and not known:
                    self.svc.log.error("refusing every job: %s", self.core.kinematics_mismatch)
            self.cond.notify_all()

    def _on_feedback(self, tick: int, force_n: float, valid: bool, reason: str = "") -> None:
        with self.cond:
            if valid:
                self.feedback_gaps.arrived(time.monotonic())
            if self.feedback_delay:  # to the core just before the command it is for (_run_lockstep)
                self.held_feedback[tick] = (force_n, valid, reason)
                self.feedback_tick = max(self.feedback_tick, tick)
                self.cond.notify_all()
                return
            with self.lock:
                accepted = self.core.update_feedback(self._stamp(tick), force_n, valid, reason)
            if accepted or not valid:
                self.feedback_tick = max(self.feedback_tick, tick)
            self.cond.notify_all()

    def _on_wrench(self, msg: Wrench) -> None:
        with self.lock:
            self.core.update_measured_force(self._stamp(msg.tick), msg.normal_force_n)
        if self.estimator_name is None:
            self._on_feedback(msg.tick, msg.normal_force_n, True)

    def _on_arm_wrench(self, msg: ArmWrench) -> None:
        with self.lock:
            self.core.update_arm_force(self._stamp(msg.tick), msg.normal_force_n)

    def _on_psd(self, msg: PsdFrame) -> None:
        with self.lock:
            self.core.update_psd(self._stamp(msg.tick), msg.psd, msg.f_start_hz, msg.df_hz, msg.clipped_fraction)

    def _on_free_speed(self, msg: FreeSpeed) -> None:
        with self.lock:
            self.core.update_free_speed(msg.hz, msg.applied)

    def _on_disc(self, msg: DiscState) -> None:
        with self.lock:
            self.core.update_disc(self._stamp(msg.tick), msg.mu_predicted, msg.mu_new, msg.replace, msg.life_used)

    def _on_estimate(self, msg: ForceEstimate) -> None:
        if msg.estimator != self.estimator_name:
            return  # another estimator's output on the same key
        self._on_feedback(msg.tick, msg.force_n, msg.valid, msg.confidence_reason)

    def _on_job_request(self, request: JobRequest, reply: Callable[[JobStatus], None]) -> None:
        """Answer one valid job request, then publish the events it caused (the runtime refuses
        the malformed ones, see :meth:`_refusal`)."""
        with self.lock:
            status = self.core.handle_request(request, self._now())
            events = self.core.drain_events()
        reply(status)
        for event in events:
            self.events.put(event)
        if status.state == "refused":
            self.svc.log.warning("refused job %r: %s", status.job_id, status.reason)
        else:
            self.svc.log.info("job %r (%s): %s", status.job_id, request.action, status.state)

    @staticmethod
    def _refusal(reason: str) -> JobStatus:
        """The answer to a job query the controller could not take (malformed, or it failed)."""
        return JobStatus(seq=0, t=0.0, job_id="", state="refused",
                         reason=fit_text(JobStatus, "reason", reason))

    def _now(self) -> float:
        return self.now_s if self.lockstep else time.monotonic()

    # ------------------------------------------------------------------ the loop (worker thread)

    def run(self) -> None:
        if self.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()

    def _run_lockstep(self) -> None:
        wait_s = self.settings.feedback_wait_s
        stop = self.svc.stop_event
        while not stop.is_set():
            with self.cond:
                if not self.cond.wait_for(lambda: self.robot_tick > self.answered_tick or stop.is_set(), 0.2):
                    continue
                if stop.is_set():
                    return
                tick = self.robot_tick
                wanted = tick - self.feedback_delay  # the feedback tick this command uses
                # Once the feedback has been silent past the watchdog, a full wait per tick would only
                # crawl through the retract; a short one still lets a returning upstream catch up.
                live = wanted - self.feedback_tick <= self.settings.watchdog_periods
                deadline = time.monotonic() + (wait_s if live else min(wait_s, STALE_FEEDBACK_WAIT_S))
                while self.feedback_tick < wanted and not stop.is_set():
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or self.robot_tick > tick:
                        break  # late feedback: answer with what we have; the core holds it
                    self.cond.wait(remaining)
                self.answered_tick = tick
                due = sorted(k for k in self.held_feedback if k <= wanted)
                with self.lock:
                    for k in due:
                        force_n, valid, reason = self.held_feedback.pop(k)
                        self.core.update_feedback(self._stamp(k), force_n, valid, reason)
            self._step_and_publish(tick, tick / self.rate_hz)

    def _run_realtime(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        stop = self.svc.stop_event
        while not stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()  # overrun: do not try to catch up with a burst
            with self.cond:
                tick = max(self.robot_tick, 0)
            self._step_and_publish(tick, time.monotonic())

    def _step_and_publish(self, tick: int, t_s: float) -> None:
        with self.lock:
            self.now_s = t_s
            try:
                out = self.core.step(t_s)
                dq, safe_stop = np.clip(out.dq_rad_s, -10.0, 10.0), out.safe_stop
            except Exception as exc:  # a bug must not leave the arm moving: stop and report
                self.svc.burst_log.warning("step", f"controller step failed at t={t_s:.3f}: {exc!r}; "
                                                   "safe stop")
                self.svc.log.debug("step failure", exc_info=True)
                self.core.abort(t_s, f"internal error: {exc!r}")
                dq, safe_stop = np.zeros(6), True
            events = self.core.drain_events()
        self.cmd_seq += 1
        self.commands.put(JointCommand(seq=self.cmd_seq, t=max(t_s, 0.0), tick=tick, dq_rad_s=dq,
                                       safe_stop=safe_stop))
        for event in events:
            self.events.put(event)
            if event.state in ("done", "failed", "stopped"):
                self.svc.log.info("job %r %s: %s %s", event.job_id, event.state, event.reason,
                                  {k: round(v, 4) for k, v in event.metrics.items()
                                   if not k.startswith(("pass", "feedback_"))})

    def _stats(self) -> dict:
        with self.cond:
            gaps = self.feedback_gaps.figures()
        with self.lock:
            return {"phase": self.core.phase, "job": self.core.job.job_id if self.core.job else "",
                    "answered_tick": self.answered_tick, "feedback_gaps": gaps, **self.core.counters}


def main(config: ControllerConfig) -> int:
    """Run the controller service until SIGTERM/SIGINT."""
    configure_logging(config.log_level)
    with Service(SERVICE_NAME, config) as svc:
        node = ControllerNode(config, svc)
        worker = threading.Thread(target=node.run, name="controller-loop", daemon=True)
        worker.start()
        svc.log.info("feedback=%s%s, %s at %g Hz, force limit %g N", config.controller.feedback,
                     f" ({node.estimator_name})" if node.estimator_name else "", config.time.mode,
                     config.time.control_rate_hz, config.controller.force_limit_n)
        svc.wait()
        worker.join(timeout=2.0)
    return 0
