"""Job client: send a :class:`JobRequest` to the controller's queryable and follow its events.

Used by ``afrg grind`` and by experiments/tests that drive a running stack.
"""

from __future__ import annotations

import json
import queue
import sys
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from afrg_shared.config import RuntimeSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import JobRequest, JobStatus, MessageError
from afrg_shared.session import open_session

FINAL = frozenset({"done", "failed", "refused", "stopped"})


class JobClientError(RuntimeError):
    """The controller did not answer (not running, wrong cell or endpoint)."""


def request_job(session: zenoh.Session, keys: CellKeys, request: JobRequest, timeout_s: float = 5.0,
                ready_timeout_s: float = 0.0) -> JobStatus:
    """Send one request to ``keys.job_control`` and return the controller's JobStatus.

    With ``ready_timeout_s`` > 0 the request is repeated while no controller answers, or while it
    refuses for lack of current robot state or feedback: a stack that is still starting.
    """
    deadline = time.monotonic() + ready_timeout_s
    while True:
        for reply in session.get(keys.job_control, payload=request.encode(), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    status = JobStatus.decode(reply.ok.payload.to_bytes())
                except MessageError as exc:
                    raise JobClientError(f"the controller answered with an invalid JobStatus: {exc}") from None
                # A controller whose inputs have not arrived yet refuses with "no current ...":
                # a stack that is still starting, so ask again while the caller is willing to wait.
                if not (status.state == "refused" and status.reason.startswith("no current")
                        and time.monotonic() < deadline):
                    return status
                break
        if time.monotonic() >= deadline:
            raise JobClientError(f"no controller answered on {keys.job_control} within "
                                 f"{max(timeout_s, ready_timeout_s):g} s")
        time.sleep(0.5)


class JobEvents:
    """Subscription to ``keys.job_events``; events are queued for :meth:`wait_final`."""

    def __init__(self, session: zenoh.Session, keys: CellKeys) -> None:
        self._queue: queue.Queue[JobStatus] = queue.Queue()
        self._sub = session.declare_subscriber(keys.job_events, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put(JobStatus.decode(sample.payload.to_bytes()))
        except MessageError:
            pass  # not ours to crash on; the controller only publishes valid JobStatus

    def wait_final(self, job_id: str, timeout_s: float, on_event=None,
                   accepted: bool = False) -> JobStatus | None:
        """The first final status (done/failed/refused/stopped) of ``job_id``, or None.

        With ``accepted`` (the controller took the job) a ``refused`` event is skipped: an
        accepted job is never refused later, so it is the answer to an earlier attempt made
        while the stack was still starting (``request_job`` with ``ready_timeout_s``).
        """
        final_states = FINAL - {"refused"} if accepted else FINAL
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                event = self._queue.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if event.job_id != job_id:
                continue
            if on_event is not None:
                on_event(event)
            if event.state in final_states:
                return event

    def close(self) -> None:
        self._sub.undeclare()


@dataclass(frozen=True)
class GrindArgs:
    job: str = "fixed-point"
    target_force_n: float = 0.0  # 0: the controller's configured default
    ramp_s: float = 0.0  # > 0: the target ramps up from contact over this long
    duration_s: float = 10.0
    feed_rate_m_s: float = 0.002
    length_m: float = 0.05
    points_m: tuple[float, ...] = ()
    repetitions: int = 1
    job_id: str = ""
    timeout_s: float = 600.0
    ready_timeout_s: float = 0.0  # retry while no controller answers, up to this long
    stop: str | None = None
    status: str | None = None
    as_json: bool = False


def _print_status(status: JobStatus, as_json: bool) -> None:
    if as_json:
        print(json.dumps({"job_id": status.job_id, "state": status.state, "reason": status.reason,
                          "progress": status.progress, "t": status.t, "metrics": status.metrics}, indent=2))
        return
    print(f"job {status.job_id!r}: {status.state}" + (f" — {status.reason}" if status.reason else ""))
    for name, value in sorted(status.metrics.items()):
        if not name.startswith("pass"):
            print(f"  {name:<32} {value:.4g}")


def run_grind(settings: RuntimeSettings, args: GrindArgs) -> int:
    """Body of ``afrg grind``: 0 if the job finished ``done``, 1 otherwise, 2 on bad input."""
    keys = CellKeys(settings.cell)
    try:
        if args.stop is not None:
            request = JobRequest(seq=0, t=0.0, action="stop", job_id=args.stop)
        elif args.status is not None:
            request = JobRequest(seq=0, t=0.0, action="status", job_id=args.status)
        else:
            request = JobRequest(seq=0, t=0.0, action="start", job_id=args.job_id, job=args.job,
                                 target_force_n=args.target_force_n, ramp_s=args.ramp_s,
                                 duration_s=args.duration_s,
                                 feed_rate_m_s=args.feed_rate_m_s, length_m=args.length_m,
                                 repetitions=args.repetitions,
                                 points_m=np.array(args.points_m, dtype=float) if args.points_m else None)
    except MessageError as exc:
        print(f"afrg grind: invalid request: {exc}", file=sys.stderr)
        return 2
    with open_session(settings.zenoh) as session:
        events = JobEvents(session, keys)
        try:
            reply = request_job(session, keys, request, ready_timeout_s=args.ready_timeout_s)
        except JobClientError as exc:
            print(f"afrg grind: {exc}", file=sys.stderr)
            return 1
        if request.action != "start" or reply.state in FINAL:
            _print_status(reply, args.as_json)
            return 0 if reply.state not in ("refused", "failed") else 1
        if not args.as_json:
            print(f"job {reply.job_id!r} started ({reply.state}); waiting for the result...")

        def progress(event: JobStatus) -> None:
            if not args.as_json and event.state not in FINAL:
                print(f"  t={event.t:8.2f} s  {event.state:<8} {100 * event.progress:5.1f} %  {event.reason}")

        try:
            final = events.wait_final(reply.job_id, args.timeout_s, progress, accepted=True)
        except KeyboardInterrupt:
            request_job(session, keys, JobRequest(seq=0, t=0.0, action="stop", job_id=reply.job_id))
            print("afrg grind: interrupted; asked the controller to stop the job", file=sys.stderr)
            return 130
        finally:
            events.close()
        if final is None:
            print(f"afrg grind: no result for job {reply.job_id!r} within {args.timeout_s:g} s", file=sys.stderr)
            return 1
        _print_status(final, args.as_json)
        return 0 if final.state == "done" else 1
