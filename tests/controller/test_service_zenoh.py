"""`afrg controller` as a separate process over real Zenoh (loopback, free port), driven in
lock-step by a small in-test cell (the spring-contact plant) publishing Wrench + RobotState."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from afrg_controller.grind import JobEvents, request_job
from afrg_controller.plant import SpringContactPlant
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate, JobRequest, JobStatus, JointCommand
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.session import open_session

KEYS = CellKeys("cell0")


class LockstepPlantDriver:
    """Publishes tick i's Wrench and RobotState, waits for JointCommand(tick=i), steps."""

    def __init__(self, session, estimates: tuple[tuple[str, float | None], ...] = (),
                 estimate_after_command: bool = False) -> None:
        """``estimates``: (estimator name, fixed force or None for the true force) published as
        ForceEstimate after each RobotState, like the audio -> estimator chain does (with
        ``estimate_after_command`` only once the tick's command is in: an estimator slower
        than the controller, which pipelined lock-step does not wait for)."""
        self.session = session
        self.estimates = estimates
        self.estimate_after_command = estimate_after_command
        self._estimate = session.declare_publisher(KEYS.force_estimate)
        self.plant = SpringContactPlant(substeps=2)
        self.commands: dict[int, JointCommand] = {}
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.misses = 0
        self.max_abs_dq = 0.0
        self.nonzero_commands = 0
        self._wrench = session.declare_publisher(KEYS.force_measured)
        self._state = session.declare_publisher(KEYS.robot_state)
        self._sub = session.declare_subscriber(KEYS.robot_command, self._on_command)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _on_command(self, sample) -> None:
        cmd = JointCommand.decode(sample.payload.to_bytes())
        with self.cond:
            self.commands[cmd.tick] = cmd
            self.cond.notify_all()

    def _run(self) -> None:
        obs = self.plant.reset()
        while not self.stop.is_set():
            self._wrench.put(obs.wrench.encode())
            self._state.put(obs.robot_state.encode())
            if not self.estimate_after_command:
                self._publish_estimates(obs)
            with self.cond:
                got = self.cond.wait_for(lambda: obs.tick in self.commands or self.stop.is_set(), 0.5)
                cmd = self.commands.pop(obs.tick, None)
                for old in [k for k in self.commands if k < obs.tick]:
                    del self.commands[old]
            if not got or cmd is None:
                self.misses += 1
                time.sleep(0.01)  # controller not up yet: re-publish the same tick
                continue
            if self.estimate_after_command:
                self._publish_estimates(obs)
            dq = np.array(cmd.dq_rad_s)
            self.max_abs_dq = max(self.max_abs_dq, float(np.abs(dq).max()))
            self.nonzero_commands += bool(np.any(dq != 0.0))
            obs = self.plant.step(dq)
            self.tick = obs.tick

    def _publish_estimates(self, obs) -> None:
        for name, value in self.estimates:
            force = self.plant.fn if value is None else value
            self._estimate.put(ForceEstimate(seq=obs.tick, t=obs.t, tick=obs.tick, force_n=force,
                                             estimator=name, valid=True).encode())

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)
        self._sub.undeclare()


@pytest.fixture
def stack(endpoint, processes, request):
    feedback, estimates, *pipelined = getattr(request, "param", ("ft", ()))
    extra = ["--set", "time.feedback_delay_ticks=1", "--set", "controller.feedback_wait_s=10"] if pipelined else \
        ["--set", "controller.feedback_wait_s=0.2"]
    proc = processes.start("controller", afrg_argv("controller", "--listen", endpoint, "--feedback", feedback,
                                                   *extra))
    session = open_session(ZenohSettings(connect=[endpoint]))
    driver = LockstepPlantDriver(session, estimates, estimate_after_command=bool(pipelined))
    events = JobEvents(session, KEYS)
    driver.thread.start()
    try:
        assert wait_for(lambda: getattr(driver, "tick", 0) > 5, timeout_s=30.0), proc.output()
        yield session, driver, events, proc
    finally:
        events.close()
        driver.close()
        session.close()


def _request(session, **fields) -> JobStatus:
    return request_job(session, KEYS, JobRequest(seq=0, t=0.0, **fields), timeout_s=5.0)


def test_job_start_status_stop_round_trip_over_zenoh(stack):
    session, driver, events, proc = stack
    started = _request(session, action="start", job_id="zj", job="fixed-point", target_force_n=3.0,
                       duration_s=30.0)
    assert started.state == "approach", started.reason
    assert wait_for(lambda: _request(session, action="status", job_id="zj").state in ("contact", "grind"),
                    timeout_s=30.0), proc.output()
    status = _request(session, action="status", job_id="zj")
    assert status.job_id == "zj" and status.state in ("contact", "grind")
    stopping = _request(session, action="stop", job_id="zj")
    assert stopping.state == "retract"
    final = events.wait_final("zj", timeout_s=30.0)
    assert final is not None and final.state == "stopped", proc.output()
    assert _request(session, action="status", job_id="zj").state == "stopped"
    assert driver.plant.fn == 0.0  # back off the work
    assert proc.alive()


def test_invalid_requests_are_refused_over_zenoh_and_the_arm_does_not_move(stack):
    session, driver, events, proc = stack
    time.sleep(0.2)
    before = driver.nonzero_commands
    q0 = driver.plant.q.copy()
    refused = _request(session, action="start", job_id="bad", target_force_n=9.0)
    assert refused.state == "refused" and "limit" in refused.reason
    refused = _request(session, action="start", job_id="bad2", job="trials", points_m=np.array([0.5]))
    assert refused.state == "refused" and "not on the edge" in refused.reason
    # a payload that is not a JobRequest at all
    replies = list(session.get(KEYS.job_control, payload=b"\x93garbage", timeout=5.0))
    status = JobStatus.decode(replies[0].ok.payload.to_bytes())
    assert status.state == "refused" and "invalid job request" in status.reason
    time.sleep(0.3)
    assert driver.nonzero_commands == before
    np.testing.assert_array_equal(driver.plant.q, q0)
    assert proc.alive()


def test_afrg_grind_submits_a_job_and_prints_its_result(stack, endpoint, capsys):
    from afrg_controller.grind import GrindArgs, run_grind
    from afrg_shared.config import RuntimeSettings

    settings = RuntimeSettings(zenoh=ZenohSettings(connect=[endpoint]))
    code = run_grind(settings, GrindArgs(job="fixed-point", target_force_n=3.0, duration_s=1.5,
                                         job_id="cli", timeout_s=60.0))
    out = capsys.readouterr().out
    assert code == 0, out
    assert "job 'cli': done" in out
    assert "steady_state_error_n" in out and "rise_time_s" in out
    code = run_grind(settings, GrindArgs(job="fixed-point", target_force_n=-1.0, job_id="neg"))
    assert code == 1
    assert "refused" in capsys.readouterr().out


# the psdregnet estimate is the true force; a decoy "baseline" estimate on the same key reads 100 N
@pytest.mark.parametrize("stack", [("acoustic", (("baseline", 100.0), ("psdregnet", None)))], indirect=True)
def test_acoustic_feedback_uses_only_the_named_estimator(stack):
    session, driver, events, proc = stack
    started = _request(session, action="start", job_id="ac", target_force_n=3.0, duration_s=2.0)
    assert started.state == "approach", started.reason
    final = events.wait_final("ac", timeout_s=60.0)
    assert final is not None and final.state == "done", (final, proc.output())
    assert abs(final.metrics["feedback_mean_force_n"] - 3.0) < 0.3


# acoustic feedback that never comes: every tick is still answered (no deadlock) and jobs are refused
@pytest.mark.parametrize("stack", [("acoustic", ())], indirect=True)
def test_missing_feedback_in_lockstep_does_not_deadlock_and_refuses_jobs(stack):
    session, driver, events, proc = stack
    tick = driver.tick
    assert wait_for(lambda: driver.tick >= tick + 10, timeout_s=20.0)
    refused = _request(session, action="start", job_id="nofb", target_force_n=3.0)
    assert refused.state == "refused" and "feedback" in refused.reason
    assert driver.nonzero_commands == 0


# pipelined lock-step: each estimate comes only after the command of its tick; command i waits
# for the estimate of tick i - 1 alone, so the loop runs (serially every tick would wait the 10 s
# controller.feedback_wait_s) and closes on one-tick-old feedback
@pytest.mark.parametrize("stack", [("acoustic", (("psdregnet", None),), "pipelined")], indirect=True)
def test_pipelined_lockstep_commands_tick_i_on_the_feedback_of_tick_i_minus_1(stack):
    session, driver, events, proc = stack
    started = _request(session, action="start", job_id="pipe", target_force_n=3.0, duration_s=2.0)
    assert started.state == "approach", started.reason
    final = events.wait_final("pipe", timeout_s=120.0)
    assert final is not None and final.state == "done", (final, proc.output())
    assert abs(final.metrics["feedback_mean_force_n"] - 3.0) < 0.3
