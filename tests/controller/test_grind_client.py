"""The job client of ``afrg grind``: events over real Zenoh on loopback."""

from __future__ import annotations

import time

from afrg_controller.grind import JobEvents
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import JobStatus
from afrg_shared.procs import free_port
from afrg_shared.session import open_session

KEYS = CellKeys()


def _status(seq: int, job_id: str, state: str, reason: str = "") -> JobStatus:
    return JobStatus(seq=seq, t=0.1 * seq, job_id=job_id, state=state, reason=reason)


def test_an_accepted_job_waits_past_the_refusal_of_an_earlier_attempt_with_the_same_id():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohSettings(listen=[endpoint])) as controller, \
            open_session(ZenohSettings(connect=[endpoint])) as client:
        events = JobEvents(client, KEYS)
        pub = controller.declare_publisher(KEYS.job_events)
        time.sleep(0.5)  # the subscription reaches the publisher's side
        # the first attempt came before robot state did; the retry was accepted and runs
        for status in (_status(1, "j", "refused", "no current robot state"), _status(2, "j", "approach"),
                       _status(3, "other", "done"), _status(4, "j", "done", "1 pass(es) completed")):
            pub.put(status.encode())
        final = events.wait_final("j", timeout_s=5.0, accepted=True)
        assert final is not None and (final.state, final.seq) == ("done", 4)
        # a client that was refused outright sees the refusal
        pub.put(_status(5, "k", "refused", "target above the force limit").encode())
        refused = events.wait_final("k", timeout_s=5.0)
        assert refused is not None and refused.state == "refused"
        events.close()
