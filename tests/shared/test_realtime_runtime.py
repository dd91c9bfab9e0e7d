"""What a service does for real time (afrg_shared.runtime): SCHED_FIFO for its threads and a
start-up heap kept out of the garbage collector. Changes of scheduling run in a child process,
so the test process itself keeps the normal scheduler."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap

import pytest

from afrg_shared.config import TimeSettings
from afrg_shared.runtime import apply_realtime_priority
from prerequisites import missing_prerequisite


#: A lock-step service's start: whether it inherited SCHED_FIFO, and whether it runs normally after.
LOCK_STEP_CHILD = """
import logging, os, threading
from afrg_shared.config import TimeSettings
from afrg_shared.runtime import apply_realtime_priority
inherited = os.sched_getscheduler(0) == os.SCHED_FIFO
apply_realtime_priority(TimeSettings(mode="lockstep", realtime_priority=10), logging.getLogger("t"))
t = threading.Thread(target=lambda: None); t.start(); t.join()
print(inherited, os.sched_getscheduler(0) == os.SCHED_OTHER)
"""


def _run_child(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def test_real_time_priority_reaches_the_threads_started_before_and_after_it():
    try:
        os.sched_getscheduler(0)
    except AttributeError:
        missing_prerequisite("real-time priority", "os.sched_setscheduler is not available on this OS")
    out = _run_child("""
        import logging, os, threading
        from afrg_shared.config import TimeSettings
        from afrg_shared.runtime import apply_realtime_priority
        stop = threading.Event()
        before = threading.Thread(target=stop.wait); before.start()
        ok = apply_realtime_priority(TimeSettings(mode="realtime", realtime_priority=7), logging.getLogger("t"))
        after = threading.Thread(target=stop.wait); after.start()
        policies = {t.native_id: (os.sched_getscheduler(t.native_id), os.sched_getparam(t.native_id).sched_priority)
                    for t in (threading.main_thread(), before, after)}
        stop.set()
        print(ok, sorted(set(policies.values())) == [(os.SCHED_FIFO, 7)], policies)
    """)
    if out.startswith("False"):
        missing_prerequisite("real-time priority", f"SCHED_FIFO was refused to this user: {out.strip()}")
    assert out.startswith("True True"), out


@pytest.mark.parametrize("settings", [TimeSettings(mode="lockstep", realtime_priority=7),
                                      TimeSettings(mode="realtime", realtime_priority=0)])
def test_lock_step_or_priority_zero_leaves_the_normal_scheduler_alone(settings, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: calls.append(a), raising=False)
    assert not apply_realtime_priority(settings, logging.getLogger("t"))
    assert calls == []


def test_a_lock_step_service_started_by_a_real_time_parent_drops_the_inherited_priority():
    """A lock-step service runs as fast as it can: under an inherited SCHED_FIFO (a real-time
    parent, a test process that ran a real-time tool) it would starve the machine."""
    out = _run_child(f"""
        import os, subprocess, sys
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        except OSError as exc:
            print("refused", exc)
            raise SystemExit(0)
        print(subprocess.run([sys.executable, "-c", {LOCK_STEP_CHILD!r}], capture_output=True, text=True,
                             check=True).stdout)
    """)
    if out.startswith("refused"):
        missing_prerequisite("real-time priority", f"SCHED_FIFO was refused to this user: {out.strip()}")
    assert out.split() == ["True", "True"], out


def test_a_refused_priority_is_a_warning_and_the_service_runs_on(monkeypatch, caplog):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    with caplog.at_level(logging.WARNING):
        assert not apply_realtime_priority(TimeSettings(mode="realtime", realtime_priority=10), logging.getLogger("t"))
    assert "time.realtime_priority = 10 not taken" in caplog.text and "Operation not permitted" in caplog.text


def test_a_service_process_keeps_what_it_loaded_out_of_the_garbage_collector():
    out = _run_child("""
        import gc
        from afrg_shared.config import RuntimeSettings
        from afrg_shared.runtime import Service
        assert gc.get_freeze_count() == 0
        with Service("probe", RuntimeSettings()) as svc:
            print(gc.get_freeze_count())
    """)
    assert int(out.split()[-1]) > 10_000, out  # every object of the imports (zenoh, numpy, msgpack)
