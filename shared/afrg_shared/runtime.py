"""The service runtime: one way for every service to start, count, report health and stop.

A :class:`Service` owns the Zenoh session of one process. It declares the liveliness token
``afrg/<cell>/health/<name>``, serves its message counters on ``.../stats``, turns SIGTERM and
SIGINT into a clean stop, and wraps subscriptions so that a payload which does not decode is
dropped, counted and logged once per burst instead of reaching (or crashing) the core::

    with Service("estimator", settings) as svc:
        pub = svc.publisher(svc.keys.force_estimate)
        svc.subscribe(svc.keys.audio_psd, PsdFrame, on_frame)
        svc.wait()
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

import msgpack
import zenoh

from .config import RuntimeSettings, TimeSettings
from .keys import CellKeys
from .codec import MAX_ERROR_CHARS, clip_text
from .messages import Message, MessageError, decode_any
from .session import open_session

M = TypeVar("M", bound=Message)

log = logging.getLogger("afrg")


class BurstLog:
    """Log the first event of a burst, then at most one summary line per ``interval_s``."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = defaultdict(int)
        self._lock = threading.Lock()

    def warning(self, topic: str, message: str, *, exc_info: BaseException | None = None) -> bool:
        """Log ``message`` under ``topic`` unless one was logged less than an interval ago.

        ``exc_info``: an exception whose traceback goes with the line, if one is written (so a
        burst of failures gives one traceback, not one per failure).
        Returns whether a line was written.
        """
        now = self._clock()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self._interval_s:
                self._suppressed[topic] += 1
                return False
            suppressed = self._suppressed.pop(topic, 0)
            self._last[topic] = now
        extra = f" ({suppressed} similar suppressed)" if suppressed else ""
        self._logger.warning("%s%s", message, extra, exc_info=exc_info)
        return True


@dataclass
class KeyCounters:
    received: int = 0
    published: int = 0
    invalid: int = 0
    dropped: int = 0


class TypedPublisher(Generic[M]):
    """A Zenoh publisher that encodes messages and counts them."""

    def __init__(self, service: "Service", key: str, express: bool, block: bool) -> None:
        self._service = service
        self.key = key
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = service.session.declare_publisher(key, congestion_control=congestion, express=express)

    def put(self, msg: Message) -> None:
        self._pub.put(msg.encode())
        self._service.count(self.key, "published")

    def undeclare(self) -> None:
        self._pub.undeclare()


class Service:
    """Runtime of one service process (see module docstring)."""

    def __init__(self, name: str, settings: RuntimeSettings, *, handle_signals: bool = True,
                 session: zenoh.Session | None = None) -> None:
        self.name = name
        self.settings = settings
        self.keys = CellKeys(settings.cell)
        self.keys.health(name)  # validates the name early
        self.stop_event = threading.Event()
        self.started_at = time.monotonic()
        self._handle_signals = handle_signals
        self._external_session = session
        self._session: zenoh.Session | None = None
        self._counters: dict[str, KeyCounters] = defaultdict(KeyCounters)
        self._counter_lock = threading.Lock()
        self._declared: list = []
        self._extra_stats: dict[str, Callable[[], object]] = {}
        self._inputs: dict[str, dict[str, str]] = {}
        self.burst_log = BurstLog(logging.getLogger(f"afrg.{name}"))
        self.log = logging.getLogger(f"afrg.{name}")
        self._old_handlers: dict[int, object] = {}

    # ---------------------------------------------------------------- lifecycle

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"service {self.name} is not started (use it as a context manager)")
        return self._session

    def __enter__(self) -> "Service":
        apply_realtime_priority(self.settings.time, self.log)  # before Zenoh starts its threads
        self._session = self._external_session or open_session(self.settings.zenoh)
        self._declared.append(self._session.liveliness().declare_token(self.keys.health(self.name)))
        self._declared.append(self._session.declare_queryable(self.keys.stats(self.name), self._on_stats_query))
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
            freeze_start_up_heap()  # the process is this service's: what it loaded stays
        self.log.info("started on cell %s (zenoh %s, connect=%s, listen=%s)", self.settings.cell,
                      self.settings.zenoh.mode, list(self.settings.zenoh.connect),
                      list(self.settings.zenoh.listen))
        return self

    def __exit__(self, *exc) -> None:
        self.stop_event.set()
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
        self._old_handlers.clear()
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # already closed or undeclared: nothing left to release
                pass
        self._declared.clear()
        if self._session is not None and self._external_session is None:
            self._session.close()
        self._session = None
        self.log.info("stopped")

    def _on_signal(self, signum, _frame) -> None:
        self.log.info("received %s, shutting down", signal.Signals(signum).name)
        self.stop_event.set()

    def stop(self) -> None:
        self.stop_event.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until stopped (signal or :meth:`stop`); return whether it stopped."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.stop_event.is_set():
            remaining = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if remaining <= 0:
                return False
            self.stop_event.wait(remaining)  # short waits keep signal handlers responsive
        return True

    # ---------------------------------------------------------------- counters

    def count(self, key: str, what: str, n: int = 1) -> None:
        with self._counter_lock:
            c = self._counters[key]
            setattr(c, what, getattr(c, what) + n)

    def counters(self, key: str) -> KeyCounters:
        with self._counter_lock:
            c = self._counters[key]
            return KeyCounters(c.received, c.published, c.invalid, c.dropped)

    def add_stats(self, name: str, getter: Callable[[], object]) -> None:
        """Expose one more figure (msgpack-serialisable) in the stats reply."""
        self._extra_stats[name] = getter

    def stats(self) -> dict:
        with self._counter_lock:
            keys = {k: vars(c).copy() for k, c in self._counters.items()}
        extra = {}
        for name, getter in self._extra_stats.items():
            try:
                extra[name] = getter()
            except Exception as exc:  # a broken getter must not break the health endpoint
                extra[name] = f"error: {exc}"
        return {"service": self.name, "cell": self.settings.cell,
                "uptime_s": time.monotonic() - self.started_at, "keys": keys,
                "inputs": {k: dict(v) for k, v in self._inputs.items()}, **extra}

    def _on_stats_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.stats(self.name), msgpack.packb(self.stats(), use_bin_type=True))

    # ---------------------------------------------------------------- pub/sub

    def publisher(self, key: str, *, express: bool = True, block: bool = False) -> TypedPublisher:
        """A typed publisher on ``key``.

        ``express`` sends each message at once (no batching: lowest latency). ``block`` makes a
        full transmit queue wait instead of dropping: for messages that must arrive. Streams of
        the control loop use :meth:`loop_publisher`, which chooses by the time mode.
        """
        pub = TypedPublisher(self, key, express, block)
        self._declared.append(pub)
        return pub

    def loop_publisher(self, key: str) -> TypedPublisher:
        """A publisher for a stream of the control loop (audio, PSD, estimate, state, command).

        Lock-step must lose nothing: one lost PSD frame empties the estimator's 40-frame stack
        and trips the controller's watchdog, so a full queue waits (a slow bystander such as the
        telemetry bridge then paces the simulation instead of breaking it). Real time prefers
        fresh data to complete data: a full queue drops, and the receivers flag the gap.
        """
        return self.publisher(key, block=self.settings.time.mode == "lockstep")

    def _decoded(self, key: str, decode: Callable[[bytes], M], payload: bytes | None) -> tuple[M | None, str]:
        """Count one arrival on ``key`` and decode it: ``(message, "")``, or ``(None, why)`` once it
        has been counted invalid and logged (once per burst).

        The one place where a payload becomes a message, for every subscriber and queryable: a
        :class:`MessageError` is the expected refusal; any other exception is a codec bug, which
        must not cost the accounting either, so it is counted the same way and its traceback goes
        with the burst's one log line. ``why`` has at most
        :data:`~afrg_shared.codec.MAX_ERROR_CHARS` characters.
        """
        self.count(key, "received")
        try:
            if payload is None:
                raise MessageError("no payload")
            return decode(payload), ""
        except Exception as exc:  # see the docstring
            self.count(key, "invalid")
            expected = isinstance(exc, MessageError)
            why = clip_text(str(exc) if expected else f"{type(exc).__name__} in the decoder", MAX_ERROR_CHARS)
            self.burst_log.warning(f"invalid:{key}", f"dropped invalid payload on {key}: {why}",
                                   exc_info=None if expected else exc)
            return None, why

    def _handled(self, key: str, callback: Callable[..., None], *args) -> BaseException | None:
        """Run a handler; an exception counts as dropped on ``key``, is logged once per burst (with
        its traceback) and returned."""
        try:
            callback(*args)
            return None
        except Exception as exc:
            self.count(key, "dropped")
            self.burst_log.warning(f"error:{key}", f"handler for {key} failed: {clip_text(repr(exc), MAX_ERROR_CHARS)}",
                                   exc_info=exc)
            return exc

    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[M], None]) -> None:
        """Subscribe to ``key``; ``callback`` only ever sees valid ``msg_type`` messages.

        Runs on a Zenoh thread. Each payload counts as received; one that does not decode counts
        as invalid (see :meth:`_decoded`); an exception in ``callback`` counts as dropped. Both
        are logged once per burst and never reach Zenoh.
        """
        self._inputs[key] = {"via": "subscriber", "kind": msg_type.KIND}

        def on_sample(sample: zenoh.Sample) -> None:
            msg, _ = self._decoded(key, msg_type.decode, sample.payload.to_bytes())
            if msg is not None:
                self._handled(key, callback, msg)

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_any(self, key: str, callback: Callable[[str, Message], None]) -> None:
        """Subscribe to every message kind under ``key`` (e.g. ``keys.all``); counters are
        kept per concrete key. ``callback(key, message)`` only sees valid messages."""
        self._inputs[key] = {"via": "subscriber", "kind": "*"}

        def on_sample(sample: zenoh.Sample) -> None:
            concrete = str(sample.key_expr)
            msg, _ = self._decoded(concrete, decode_any, sample.payload.to_bytes())
            if msg is not None:
                self._handled(concrete, callback, concrete, msg)

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def serve(self, key: str, request_type: type[M], handler: Callable[[M, Callable[[Message], None]], None],
              refusal: Callable[[str], Message]) -> None:
        """Answer queries on ``key`` that carry a ``request_type`` message, with a message back.

        ``handler(request, reply)`` sees valid requests only and answers with ``reply(message)``,
        once (it may go on working after, e.g. publish the events its reply announced). Every query
        counts as received and gets exactly one reply: one that does not decode counts as invalid
        and is answered ``refusal("invalid job request: <why>")`` (for a ``job_request``); a
        handler that raises before replying counts as dropped and is answered
        ``refusal("internal error on the job request: <exception type>")``.
        The reason has at most :data:`~afrg_shared.codec.MAX_ERROR_CHARS` characters; ``refusal``
        still fits it to its message (:func:`~afrg_shared.codec.fit_text`). Should building or
        sending the refusal fail too, the query gets a Zenoh error reply.
        """
        self._inputs[key] = {"via": "queryable", "kind": request_type.KIND}
        what = request_type.KIND.replace("_", " ")

        def on_query(query: zenoh.Query) -> None:
            replied = False

            def reply(msg: Message) -> None:
                nonlocal replied
                if replied:
                    raise RuntimeError(f"a query on {key} was answered twice")
                query.reply(key, msg.encode())
                replied = True
                self.count(key, "published")

            payload = query.payload
            request, why = self._decoded(key, request_type.decode, None if payload is None else payload.to_bytes())
            if request is not None:
                failure = self._handled(key, handler, request, reply)
                if failure is None or replied:
                    return
                why = f"internal error on the {what}: {type(failure).__name__}"
            else:
                why = clip_text(f"invalid {what}: {why}", MAX_ERROR_CHARS)
            try:
                reply(refusal(why))
            except Exception as exc:  # the refusal itself failed: still answer
                self.burst_log.warning(f"refusal:{key}", f"refusal on {key} failed: {exc!r}", exc_info=exc)
                query.reply_err(why.encode())

        self._declared.append(self.session.declare_queryable(key, on_query))

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer raw queries on ``key`` (payloads that are not messages; for messages use
        :meth:`serve`). Each query counts as received; a handler that raises counts as dropped,
        is logged once per burst and answered with a Zenoh error reply."""
        self._inputs[key] = {"via": "queryable", "kind": ""}

        def on_query(query: zenoh.Query) -> None:
            self.count(key, "received")
            if self._handled(key, handler, query) is not None:
                query.reply_err(f"query handler for {key} failed".encode())

        self._declared.append(self.session.declare_queryable(key, on_query))


def freeze_start_up_heap() -> None:
    """Keep everything allocated so far (imports, the model, the MuJoCo scene) out of Python's
    cyclic garbage collector from now on.

    A full collection walks every tracked object: in the estimator's process (~170,000 objects
    once torch and the model are loaded) one took 120 ms on this machine, and it came about 13 s
    into every real-time run, stalling the estimates past the controller's 40 ms watchdog. After
    ``gc.freeze()`` a full collection walks only what the loop allocated since.
    """
    gc.collect()
    gc.freeze()


def apply_realtime_priority(settings: TimeSettings, log: logging.Logger) -> bool:
    """In real time with ``time.realtime_priority`` > 0, run every thread of this process under
    ``SCHED_FIFO`` at that priority: those started so far (a BLAS pool the imports made works for
    the control step too) and, since Linux threads inherit the policy, those started from now on.

    Otherwise (lock-step, or priority 0) a real-time policy inherited from the parent process is
    dropped: a lock-step service runs as fast as it can and, under ``SCHED_FIFO``, would starve
    the machine. A priority it may not take (no ``CAP_SYS_NICE``, not Linux) is logged and the
    service runs on the normal scheduler. Returns whether the priority was taken.
    """
    priority = settings.realtime_priority if settings.mode == "realtime" else 0
    if priority <= 0:
        try:
            if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
                _set_every_thread(os.SCHED_OTHER, 0)
                log.info("dropped the real-time priority inherited from the parent process")
        except (AttributeError, OSError):
            pass  # no such scheduler calls here: nothing was inherited either
        return False
    try:
        _set_every_thread(os.SCHED_FIFO, priority)
    except (AttributeError, OSError) as exc:  # AttributeError: no sched_setscheduler on this OS
        log.warning("time.realtime_priority = %d not taken (%s): running on the normal scheduler, "
                    "so other work on this machine delays the loop", priority, exc)
        return False
    log.info("real-time priority: SCHED_FIFO %d", priority)
    return True


def _set_every_thread(policy: int, priority: int) -> None:
    """``policy`` at ``priority`` for this thread (which the threads it starts inherit) and for
    every other thread of the process."""
    param = os.sched_param(priority)
    os.sched_setscheduler(0, policy, param)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), policy, param)
        except ProcessLookupError:
            pass  # the thread ended meanwhile


def query_stats(session: zenoh.Session, keys: CellKeys, service: str, timeout_s: float = 2.0) -> dict | None:
    """Ask one service for its counters; ``None`` if it does not answer in time."""
    for reply in session.get(keys.stats(service), timeout=timeout_s):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    return None


def configure_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level, logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
