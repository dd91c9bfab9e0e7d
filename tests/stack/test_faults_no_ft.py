"""Safety without an F/T sensor (issue 17 item 3), on the simulated stack: router, robot_sim with
``ft_sensor.enabled = false``, audio, the PSDRegNet estimator and the controller, each its own
process (afrg_stack.cellrun.LoopbackStack, lock-step), acoustic feedback.

One stack grinds five fixed-point jobs; robot_sim's ``[faults]`` schedule hits the first four
one second after each job's contact onset (microphone unplugged, clipping, a stalling tool, an
audio clock jump) and the test kills the estimator (SIGKILL) in the fifth. For every job, in
ticks (lock-step, so wall-clock scheduling does not enter the bounds):

* the job fails, with the retract inside the grind, after the fault began;
* the retract comes at most 3 control periods after the first tick at which a channel could
  see the fault: an invalid estimate (or the first tick without one, for the killed estimator), a
  PSD frame with clipped audio, a rotation peak below the stall ratio, an estimate over the
  hard limit's trip point, the arm's force estimate over the estimate by the disagreement bound;
* the true force (ProcessTruth) never reaches the hard limit.

The speed-controlled tool, whose pitch does not move with load, is ``afrg up --no-ft`` as a user
runs it (test_a_speed_controlled_tool_ends_afrg_up_no_ft_in_a_fault).
"""

from __future__ import annotations

import json
import math
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from afrg_controller.config import ControllerSettings
from afrg_shared.messages import (ArmWrench, ForceEstimate, JobRequest, JobStatus, MessageError, ProcessTruth,
                                  PsdFrame)
from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for
from afrg_shared.spectrum import peak_frequency, peak_to_floor

pytestmark = pytest.mark.timeout(900)

SETTINGS = ControllerSettings()  # the services run with the default controller settings
RATE_HZ = 100.0
AFTER_CONTACT_S = 1.0
SCENARIO_FAULTS = ("mic_unplugged", "clipping", "stall", "clock_jump")
SCENARIO = f"""material = "aa6061"
[ft_sensor]
enabled = false
[faults]
kinds = {json.dumps(list(SCENARIO_FAULTS))}
after_contact_s = {AFTER_CONTACT_S}
duration_s = 1.5
"""
#: retract at most this many control periods after the first tick a channel could see the fault
BOUND_PERIODS = 3


class FaultRecorder:
    """Per tick: the true force and contact, the estimate's validity, the PSD's peak and clipping."""

    def __init__(self, session, keys) -> None:
        self.lock = threading.Lock()
        self.truth: dict[int, tuple[float, bool]] = {}
        self.estimate: dict[int, tuple[bool, float, str]] = {}
        self.psd: dict[int, tuple[float, float, float]] = {}  # tick -> (peak Hz, peak/floor, clipped)
        self.arm: dict[int, float] = {}  # tick -> the arm's normal force estimate
        self.arm_bias_n = 0.0  # as the controller biases it at the pass start
        self.statuses: list[JobStatus] = []

        def sub(key, cls, store):
            def on_sample(sample) -> None:
                try:
                    msg = cls.decode(sample.payload.to_bytes())
                except MessageError:
                    return
                with self.lock:
                    store(msg)
            return session.declare_subscriber(key, on_sample)

        self.subs = [
            sub(keys.process_truth, ProcessTruth,
                lambda m: self.truth.__setitem__(m.tick, (m.fn_true_n, m.in_contact))),
            sub(keys.force_estimate, ForceEstimate,
                lambda m: self.estimate.__setitem__(m.tick, (m.valid, m.force_n, m.confidence_reason))),
            sub(keys.audio_psd, PsdFrame, lambda m: self.psd.__setitem__(m.tick, (
                peak_frequency(m.psd, m.f_start_hz, m.df_hz), peak_to_floor(m.psd), m.clipped_fraction))),
            sub(keys.force_arm, ArmWrench, lambda m: self.arm.__setitem__(m.tick, m.normal_force_n)),
            sub(keys.job_events, JobStatus, self.statuses.append),
        ]

    def tare_arm(self, tick: int) -> None:
        """The arm's bias as the controller takes it at a pass start at ``tick`` (the mean over
        ``ft_bias_window_s`` up to it)."""
        n = max(1, int(round(SETTINGS.ft_bias_window_s * RATE_HZ)))
        with self.lock:
            window = [self.arm[k] for k in range(tick - n + 1, tick + 1) if k in self.arm]
        self.arm_bias_n = float(np.mean(window)) if window else 0.0

    def newest_tick(self) -> int:
        with self.lock:
            return max(self.truth, default=-1)

    def final(self, job_id: str) -> JobStatus | None:
        with self.lock:
            return next((s for s in self.statuses if s.job_id == job_id and s.state in ("done", "failed", "stopped")),
                        None)

    def has_state(self, job_id: str, state: str, min_progress: float = 0.0) -> bool:
        with self.lock:
            return any(s.job_id == job_id and s.state == state and s.progress >= min_progress for s in self.statuses)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _abnormal(rec: FaultRecorder, tick: int) -> str:
    """What a channel could see at ``tick`` ("" if nothing)."""
    est = rec.estimate.get(tick)
    if est is None:
        return "no estimate"
    valid, force, reason = est
    if not valid:
        return f"invalid estimate ({reason})"
    if force > SETTINGS.force_limit_n - SETTINGS.force_trip_margin_n:
        return f"estimate {force:.2f} N over the trip point"
    arm = rec.arm.get(tick)
    if arm is not None and arm - rec.arm_bias_n - force > SETTINGS.arm_disagreement_n:
        return f"arm estimate {arm - rec.arm_bias_n:.1f} N over the estimate {force:.1f} N"
    psd = rec.psd.get(tick)
    if psd is not None:
        hz, dominance, clipped = psd
        if clipped > SETTINGS.clip_trip_fraction:
            return f"clipped audio {clipped:.3f}"
        if dominance >= SETTINGS.stall_min_peak_to_floor and hz < SETTINGS.stall_speed_ratio * SETTINGS.tool_free_speed_hz:
            return f"rotation peak {hz:.0f} Hz"
    return ""


def _check_job(rec: FaultRecorder, job_id: str, start_tick: int, label: str, *, killed: bool = False) -> dict:
    final = rec.final(job_id)
    assert final is not None and final.state == "failed", (label, final)
    with rec.lock:
        statuses = [s for s in rec.statuses if s.job_id == job_id]
        ticks = sorted(k for k in rec.truth if k >= start_tick and k <= round(final.t * RATE_HZ))
        onset = next(k for k in ticks if rec.truth[k][1])
        retract = next(s for s in statuses if s.state == "retract" and s.reason == final.reason)
        retract_tick = int(round(retract.t * RATE_HZ))
        states = [s.state for s in statuses]
        assert "grind" in states and states.index("grind") < states.index("retract"), (label, states)
        fault_tick = onset + int(round(AFTER_CONTACT_S * RATE_HZ))
        if killed:  # the first tick after the last estimate the estimator published
            fault_tick = max(k for k in rec.estimate if k <= retract_tick) + 1
            detection, what = fault_tick, "no estimate"
        else:
            detection, what = next(((k, why) for k in ticks if k >= fault_tick and (why := _abnormal(rec, k))),
                                   (None, ""))
        max_true = max(rec.truth[k][0] for k in ticks)
    assert detection is not None, (label, "no channel ever saw the fault", final.reason)
    assert fault_tick <= retract_tick, (label, "retracted before the fault", retract_tick, fault_tick, final.reason)
    delay = retract_tick - detection
    assert 0 <= delay <= BOUND_PERIODS, (label, what, detection, retract_tick, final.reason)
    assert max_true < SETTINGS.force_limit_n, (label, max_true)
    assert max_true > 1.0, (label, max_true)  # it was grinding when the fault came
    print(f"\n{label}: detected at +{detection - fault_tick} ticks ({what}); retract {delay} periods later: "
          f"{final.reason[:110]}; max true force {max_true:.2f} N")
    return {"delay_periods": delay, "max_fn_true_n": max_true, "reason": final.reason}


def test_each_fault_retracts_within_3_periods_of_detection_below_the_hard_limit(stack_model, tmp_path):
    from afrg_controller.grind import request_job
    from afrg_stack.cellrun import CellRunSpec, LoopbackStack

    scenario = tmp_path / "no_ft_faults.toml"
    scenario.write_text(SCENARIO)
    spec = CellRunSpec("no-ft-faults", str(scenario), 5, "acoustic", (), model_path=str(stack_model),
                       control_rate_hz=RATE_HZ)
    results = {}
    with LoopbackStack(spec, tmp_path / "logs") as stack:
        rec = FaultRecorder(stack.session, stack.keys)
        try:
            assert wait_for(lambda: any(v for v, _, _ in list(rec.estimate.values())) or bool(stack.dead()),
                            180.0, 0.1) and not stack.dead(), stack.dead()
            labels = [*SCENARIO_FAULTS, "estimator_killed"]
            for j, label in enumerate(labels):
                job_id = f"fault-{j}-{label}"
                request = JobRequest(seq=j + 1, t=0.0, action="start", job_id=job_id, job="fixed-point",
                                     target_force_n=3.0, duration_s=6.0,
                                     points_m=np.array([0.01 + 0.015 * j]))
                reply = request_job(stack.session, stack.keys, request, timeout_s=10.0, ready_timeout_s=120.0)
                assert reply.state == "approach", (label, reply.reason)
                start_tick = int(round(reply.t * RATE_HZ))
                rec.tare_arm(start_tick)
                if label == "estimator_killed":
                    assert wait_for(lambda: rec.has_state(job_id, "grind", 0.1) or bool(stack.dead()), 300.0, 0.02)
                    estimator = next(p for p in stack.procs if p.name.startswith("estimator"))
                    estimator.send_signal(signal.SIGKILL)
                assert wait_for(lambda: rec.final(job_id) is not None or bool(set(stack.dead()) - {"estimator_psdregnet"}),
                                300.0, 0.05), (label, stack.dead())
                results[label] = _check_job(rec, job_id, start_tick, label, killed=label == "estimator_killed")
                # the next job starts from rest, once the estimates are valid again
                end = rec.newest_tick()
                assert wait_for(lambda: rec.newest_tick() > end + 150 or bool(stack.dead()), 120.0, 0.05)
                if label != "estimator_killed":
                    assert wait_for(lambda: any(rec.estimate.get(k, (False,))[0] for k in
                                                range(rec.newest_tick() - 5, rec.newest_tick() + 1)), 120.0, 0.05), \
                        (label, "the estimates never came back")
        finally:
            rec.close()
    assert set(results) == {*SCENARIO_FAULTS, "estimator_killed"}
    assert "clips" in results["clipping"]["reason"], results["clipping"]["reason"]


SPEED_CONTROLLED = 'material = "aa6061"\nspeed_control = true\n[ft_sensor]\nenabled = false\n'


@pytest.mark.timeout(600)
def test_a_speed_controlled_tool_ends_afrg_up_no_ft_in_a_fault(stack_model, tmp_path, capsys):
    # the pitch holds within 1 % up to ~8 N, so the estimate never sees the load; --free-speed makes
    # the frames relative to the tool's own free speed, so the confidence does not refuse the job
    # at the start (without it the job is refused: the set speed lies above the training range)
    scenario = tmp_path / "speed_controlled.toml"
    scenario.write_text(SPEED_CONTROLLED)
    out = tmp_path / "up"
    proc = ManagedProcess("afrg-up", afrg_argv(
        "up", "--no-ft", "--free-speed", "--scenario", str(scenario), "--job", "fixed-point", "--duration-s", "6",
        "--target-force-n", "3", "--model", str(stack_model), "--router-listen", f"tcp/127.0.0.1:{free_port()}",
        "--out", str(out), "--timeout-s", "400"), log_dir=tmp_path / "logs")
    try:
        assert wait_for(lambda: not proc.alive(), 540.0, 0.5), f"afrg up did not finish:\n{proc.output()[-3000:]}"
        log = proc.output()
    finally:
        proc.stop()
    summary = json.loads((Path(out) / "summary.json").read_text())
    assert summary["job_state"] == "failed", (summary["job_state"], summary["job_reason"], log[-2000:])
    assert "arm's TCP force estimate" in summary["job_reason"], summary["job_reason"]
    max_true = summary["max_true_force_n"]
    assert max_true is not None and math.isfinite(max_true) and 1.0 < max_true < SETTINGS.force_limit_n, summary
    with capsys.disabled():
        print(f"\nspeed-controlled tool, afrg up --no-ft --free-speed: {summary['job_state']}: "
              f"{summary['job_reason'][:140]}; max true force {max_true:.2f} N")
