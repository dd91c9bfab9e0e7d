"""Job driver for the multi-host tests: runs inside the cell's network namespace.

Joins the cell's Zenoh network (``--connect`` the router, ``--listen`` on an address the other
namespace reaches, since Zenoh routes data only over direct peer links), waits until the robot
state and valid estimates of ``--estimator`` flow, submits one job, and prints one JSON object
per line on stdout:

``{"event": "session"}``
    the session is open;
``{"event": "ready", "estimate_tick": i}``
    valid estimates arrive;
``{"event": "submitted", "state": ..., "reason": ...}``
    the controller's reply (retried while it refuses for lack of current inputs);
``{"event": "status", "state": ..., "tick": i, "reason": ...}``
    every ``JobStatus`` event of the job, as it arrives (``tick`` = ``t`` x rate);
``{"event": "final", ...}``
    the final status and what the driver saw while the job ran: the largest true normal force
    (``ProcessTruth.fn_true_n``), the truth ticks seen, the fault's tick, the last valid estimate
    received before it and the first tick after it at which the tool is out of contact.

The test that starts it reads these lines from the process's log and cuts the link or kills the
estimator when the ``grind`` status appears. Exit code 0 once a final status was printed, 3 when
the job did not end (or could not start) within the timeouts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

from afrg_controller.grind import FINAL, JobClientError, JobEvents, request_job
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate, JobRequest, JobStatus, MessageError, ProcessTruth, RobotState
from afrg_shared.session import open_session


def emit(**fields) -> None:
    print(json.dumps(fields, default=_plain), flush=True)


def _plain(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


class Observer:
    """What the driver records from the cell's streams (Zenoh callbacks only append)."""

    def __init__(self, session, keys: CellKeys, estimator: str, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.estimator = estimator
        self.lock = threading.Lock()
        self.events: list[JobStatus] = []  # the job's events, as JobEvents hands them over
        self.estimates: list[tuple[int, bool]] = []  # (tick, valid) of our estimator
        self.truth: list[tuple[int, float, bool]] = []  # (tick, fn_true_n, in_contact)
        self.robot_tick = -1
        self.recording = False
        self._subs = [
            session.declare_subscriber(keys.force_estimate, self._decoded(ForceEstimate, self._on_estimate)),
            session.declare_subscriber(keys.process_truth, self._decoded(ProcessTruth, self._on_truth)),
            session.declare_subscriber(keys.robot_state, self._decoded(RobotState, self._on_state)),
        ]

    @staticmethod
    def _decoded(msg_type, callback):
        def on_sample(sample) -> None:
            try:
                msg = msg_type.decode(sample.payload.to_bytes())
            except MessageError:
                return
            callback(msg)
        return on_sample

    def _on_estimate(self, msg: ForceEstimate) -> None:
        if msg.estimator == self.estimator:
            with self.lock:
                self.estimates.append((msg.tick, msg.valid))
                if len(self.estimates) > 200_000:
                    del self.estimates[:100_000]

    def _on_truth(self, msg: ProcessTruth) -> None:
        with self.lock:
            if self.recording:
                self.truth.append((msg.tick, msg.fn_true_n, msg.in_contact))

    def _on_state(self, msg: RobotState) -> None:
        with self.lock:
            self.robot_tick = max(self.robot_tick, msg.tick)

    def valid_streak(self) -> int:
        """How many of the latest estimates are valid and of consecutive ticks."""
        with self.lock:
            streak, prev = 0, None
            for tick, valid in reversed(self.estimates[-50:]):
                if not valid or (prev is not None and tick != prev - 1):
                    break
                streak, prev = streak + 1, tick
            return streak

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def summarize(obs: Observer, final: JobStatus) -> dict:
    rate = obs.rate_hz
    with obs.lock:
        events = list(obs.events)  # JobEvents hands over this job's events only
        truth = list(obs.truth)
        estimates = list(obs.estimates)
    fault_tick = None
    if final.state == "failed":  # the fault's retract event carries the fault as its reason
        faults = [e for e in events if e.state == "retract" and e.reason == final.reason]
        if faults:
            fault_tick = round(faults[0].t * rate)
    last_valid = None
    lift_tick = None
    if fault_tick is not None:
        before = [tick for tick, valid in estimates if valid and tick <= fault_tick]
        last_valid = max(before) if before else None
        after = [tick for tick, fn, contact in truth if tick > fault_tick and not contact]
        lift_tick = min(after) if after else None
    ticks = [t for t, _, _ in truth]
    valid_ticks = {tick for tick, valid in estimates if valid}
    missing = [t for t in range(min(ticks, default=0), max(ticks, default=-1) + 1) if t not in valid_ticks]
    gaps = []  # (first, last) tick ranges without a valid estimate while the job ran
    for t in missing:
        if gaps and gaps[-1][1] == t - 1:
            gaps[-1][1] = t
        else:
            gaps.append([t, t])
    return {
        "state": final.state, "reason": final.reason, "tick": round(final.t * rate), "metrics": final.metrics,
        "states": [e.state for e in events],
        "max_fn_true_n": max((fn for _, fn, _ in truth), default=float("nan")),
        "truth_count": len(truth), "truth_first_tick": min(ticks, default=None),
        "truth_last_tick": max(ticks, default=None),
        "fault_tick": fault_tick, "last_valid_estimate_tick": last_valid, "lift_tick": lift_tick,
        "estimate_gaps": gaps[:50],
    }


def run(args) -> int:
    keys = CellKeys(args.cell)
    session = open_session(ZenohSettings(connect=[args.connect], listen=[args.listen]))
    obs = Observer(session, keys, args.estimator, args.rate_hz)
    job_events = JobEvents(session, keys)
    emit(event="session")
    try:
        deadline = time.monotonic() + args.ready_timeout_s
        while obs.valid_streak() < 10:
            if time.monotonic() > deadline:
                emit(event="not_ready", robot_tick=obs.robot_tick, estimates=len(obs.estimates))
                return 3
            time.sleep(0.05)
        emit(event="ready", estimate_tick=obs.estimates[-1][0], robot_tick=obs.robot_tick)
        request = JobRequest(seq=1, t=0.0, action="start", job_id=args.job_id, job=args.job,
                             target_force_n=args.force_n, duration_s=args.duration_s, length_m=args.length_m,
                             feed_rate_m_s=args.feed_rate_m_s, points_m=[args.point_m])
        with obs.lock:
            obs.recording = True
        try:  # asks again while the controller refuses for lack of current inputs, up to the deadline
            reply = request_job(session, keys, request, ready_timeout_s=max(0.0, deadline - time.monotonic()))
        except JobClientError as exc:
            emit(event="no_controller", reason=str(exc))
            return 3
        emit(event="submitted", state=reply.state, reason=reply.reason, tick=round(reply.t * args.rate_hz))
        if reply.state in FINAL:
            emit(event="final", **summarize(obs, reply))
            return 0

        def on_event(e: JobStatus) -> None:
            with obs.lock:
                obs.events.append(e)
            emit(event="status", state=e.state, tick=round(e.t * args.rate_hz), reason=e.reason,
                 progress=e.progress, wall=round(time.time(), 3))

        # accepted: a refusal event is the answer to an earlier attempt, never this job's end
        final = job_events.wait_final(args.job_id, args.timeout_s, on_event, accepted=True)
        if final is None:
            emit(event="timeout", after_s=args.timeout_s)
            return 3
        time.sleep(0.3)  # the truth of the last ticks is still on its way
        emit(event="final", **summarize(obs, final))
        return 0
    finally:
        try:
            obs.close()
            job_events.close()
            session.close()
        except Exception as exc:  # zenoh.ZError: closing waits for links a partition keeps dead
            emit(event="close_error", reason=str(exc))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True, help="router endpoint")
    p.add_argument("--listen", required=True, help="where this peer listens (reachable from the other hosts)")
    p.add_argument("--cell", default="cell0")
    p.add_argument("--estimator", default="psdregnet", help="ForceEstimate.estimator to wait for")
    p.add_argument("--job", choices=("fixed-point", "line"), default="fixed-point")
    p.add_argument("--job-id", required=True)
    p.add_argument("--force-n", type=float, default=3.0)
    p.add_argument("--duration-s", type=float, default=3.0)
    p.add_argument("--length-m", type=float, default=0.01)
    p.add_argument("--feed-rate-m-s", type=float, default=0.004)
    p.add_argument("--point-m", type=float, default=0.02)
    p.add_argument("--rate-hz", type=float, default=100.0)
    p.add_argument("--ready-timeout-s", type=float, default=120.0)
    p.add_argument("--timeout-s", type=float, default=180.0)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
