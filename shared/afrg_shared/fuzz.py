"""Malformed payloads for the services' inputs, and a campaign that sends them to live services.

:class:`MalformedPayloads` draws payloads that the decoder of one input rejects: random bytes,
truncations and bit flips of real payloads, and structure-aware corruptions of their wire maps
from the message specs (wrong versions, kinds and types, NaN/Inf, wrong dtypes and shapes, nil
and deeply nested shapes, 10⁹ declared lengths, unknown and missing fields, 10–17 MB payloads).
Every payload it yields is one the decoder refuses, so a service must count each exactly once
as invalid. :func:`run_campaign` starts a router and the services on loopback, each in a cell of
its own (no traffic between them), learns every service's inputs from its stats reply, sends
``n_per_key`` payloads to each (queries for queryables, each reply checked) and reads the
counters back. ``afrg bench fuzz`` and tests/shared/test_fuzz_services.py run it.
"""

from __future__ import annotations

import dataclasses
import random
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import msgpack
import zenoh

from .codec import MAX_PAYLOAD_BYTES, Spec
from .config import ZenohSettings
from .examples import example_messages
from .keys import CellKeys
from .messages import JobStatus, Message, MessageError, ModelSwap, decode_any, message_types
from .procs import ManagedProcess, afrg_argv, free_port, wait_for
from .runtime import query_stats
from .session import open_session

#: What a service's stats call a subscription to every kind (``Service.subscribe_any``).
ANY_KIND = "*"


def _packed(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def nested_list(depth: int) -> bytes:
    """The msgpack bytes of a list nested ``depth`` deep (msgpack's packer stops at 512)."""
    return b"\x91" * depth + b"\x90"


def nested_map(depth: int) -> bytes:
    """The msgpack bytes of ``{"a": {"a": ... {}}}``, ``depth`` deep."""
    return b"\x81\xa1a" * depth + b"\x80"


def map_payload(items: Sequence[tuple[str, bytes]]) -> bytes:
    """A msgpack map whose values are given already packed (so they can be any bytes at all)."""
    n = len(items)
    head = bytes([0x80 | n]) if n <= 15 else b"\xde" + struct.pack(">H", n) if n <= 0xFFFF \
        else b"\xdf" + struct.pack(">I", n)
    return head + b"".join(_packed(k) + v for k, v in items)


def _wire_items(msg: Message) -> list[tuple[str, bytes]]:
    return [(k, _packed(v)) for k, v in msg.to_dict().items()]


def _hostile_values(rng: random.Random) -> list[bytes]:
    """Packed values no field accepts, or only by luck: each call draws a fresh few."""
    return [
        nested_list(rng.choice((500, 1000, 1100, 5000))), nested_map(rng.choice((500, 1000, 1100))),
        _packed(None), _packed(float("nan")), _packed(float("inf")), _packed(-float("inf")),
        _packed(2**64 - 1), _packed(-(2**63)), _packed(True), _packed("x" * rng.choice((1, 300, 2000))),
        _packed(b"\x00" * rng.randrange(0, 64)), _packed([1, 2, 3]), _packed({"k": 1.0}),
        b"\xc1",  # the one byte msgpack never uses
        b"\xc6" + struct.pack(">I", 10**9),  # a bin of 10^9 bytes, none of them there
        b"\xdd" + struct.pack(">I", 10**9),  # an array of 10^9 items, none of them there
    ]


def _array_mutations(spec: Spec, good: dict, rng: random.Random) -> list[dict | bytes]:
    """Corruptions of one array field's wire map (or packed raw replacements)."""
    shape, data = good["shape"], good["data"]
    wrong_dtype = rng.choice(["<f8" if spec.dtype == "<f4" else "<f4", ">f4", "|u1", "<i8", "", "f4"])
    nan = b"\x00\x00\xc0\x7f" if spec.dtype == "<f4" else b"\x00" * 6 + b"\xf8\x7f"
    return [
        {**good, "dtype": wrong_dtype},
        {**good, "shape": None},
        {**good, "shape": [10**9]},
        {**good, "shape": [len(data) + 1]},
        {**good, "shape": shape + [1]},
        {**good, "shape": [-1]},
        {**good, "shape": [1.5]},
        {**good, "data": data[:-1] if data else b"\x00"},
        {**good, "data": list(data[:8])},
        {**good, "data": nan + data[len(nan):] if len(data) >= len(nan) else nan},
        {"dtype": good["dtype"], "shape": shape},
        {**good, "extra": 1},
        _packed({"dtype": good["dtype"], "shape": shape, "data": data})[:-1],  # cut short inside
        map_payload([("dtype", _packed(good["dtype"])), ("shape", nested_list(1000)), ("data", _packed(data))]),
        map_payload([("dtype", nested_list(1000)), ("shape", _packed(shape)), ("data", _packed(data))]),
    ]


class MalformedPayloads:
    """An endless, seeded supply of payloads that the decoder of one input refuses.

    Parameters
    ----------
    kind
        The message kind the input decodes (``RobotState.KIND``, ...), or :data:`ANY_KIND` for
        an input that takes every kind (the telemetry bridge).
    seed
        Seeds the draws: the same seed gives the same payloads.
    large_every
        About one payload in this many is 10–17 MB (0: none); they cost most of a campaign's time.
    """

    def __init__(self, kind: str, seed: int = 0, large_every: int = 2000) -> None:
        self.kind = kind
        self.rng = random.Random(f"{kind}:{seed}")
        self.large_every = large_every
        types = message_types()
        self.decode: Callable[[bytes], Message] = decode_any if kind == ANY_KIND else types[kind].decode
        examples = {m.KIND: m for m in example_messages(seed)}
        self.examples = list(examples.values()) if kind == ANY_KIND else [examples[kind]]
        self.skipped_valid = 0  # draws that decoded after all (a flip in a float's low bits)

    def refused(self, payload: bytes) -> bool:
        """Whether the input's decoder refuses ``payload`` (with a MessageError, as it must)."""
        try:
            self.decode(payload)
        except MessageError:
            return True
        return False

    def __iter__(self) -> Iterator[bytes]:
        while True:
            payload = self.draw()
            if self.refused(payload):
                yield payload
            else:
                self.skipped_valid += 1

    def draw(self) -> bytes:
        """One candidate payload (most are malformed; :meth:`__iter__` keeps only those)."""
        rng = self.rng
        if self.large_every and rng.randrange(self.large_every) == 0:
            return self._large()
        msg = rng.choice(self.examples)
        good = msg.encode()
        how = rng.randrange(10)
        if how == 0:
            return rng.randbytes(rng.randrange(0, 300))
        if how == 1:
            return good[:rng.randrange(0, len(good))]
        if how == 2:
            flipped = bytearray(good)
            for _ in range(rng.randrange(1, 9)):
                pos = rng.randrange(len(flipped))
                flipped[pos] ^= 1 << rng.randrange(8)
            return bytes(flipped)
        return self._structural(msg, how)

    def _structural(self, msg: Message, how: int) -> bytes:
        rng = self.rng
        items = _wire_items(msg)
        names = [k for k, _ in items]
        if how == 3:  # the header: version or kind
            slot = rng.choice((0, 1))
            bad = rng.choice(_hostile_values(rng) + [_packed(2), _packed(0), _packed("1"), _packed("no_such_kind"),
                                                     _packed(rng.choice(list(message_types())))])
            items[slot] = (items[slot][0], bad)
            return map_payload(items)
        if how == 4:  # unknown fields
            extra = [(f"unknown_{i}" + "x" * rng.choice((0, 100)), _packed(i)) for i in range(rng.choice((1, 3, 100)))]
            return map_payload(items + extra)
        if how == 5:  # a missing field (or nothing but the header)
            required = [n for n in names[2:] if _is_required(type(msg), n)]
            if required and rng.random() < 0.8:
                gone = rng.choice(required)
                return map_payload([it for it in items if it[0] != gone])
            return map_payload(items[:2])
        specs = {f.name: f.metadata["spec"] for f in dataclasses.fields(type(msg))}
        name = rng.choice(names[2:])
        spec = specs[name]
        index = names.index(name)
        if spec.kind == "array" and how in (6, 7):
            good = msg.to_dict()[name]
            if good is None:
                good = {"dtype": spec.dtype, "shape": [1], "data": b"\x00" * (4 if spec.dtype == "<f4" else 8)}
            bad = rng.choice(_array_mutations(spec, good, rng))
            items[index] = (name, bad if isinstance(bad, bytes) else _packed(bad))
            return map_payload(items)
        items[index] = (name, rng.choice(_hostile_values(rng)))
        return map_payload(items)

    def _large(self) -> bytes:
        """A 10–17 MB payload: a valid-looking map with a huge unknown field, or past the limit."""
        size = self.rng.randrange(10_000_000, 17_000_000)
        msg = self.rng.choice(self.examples)
        blob = b"\x00" * size
        if self.rng.random() < 0.5 or size > MAX_PAYLOAD_BYTES:
            return map_payload(_wire_items(msg) + [("blob", _packed(blob))])
        return msg.encode() + blob  # trailing bytes


def _is_required(cls: type, name: str) -> bool:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def corpus_payloads(directory: Path) -> dict[str, list[tuple[str, bytes]]]:
    """The reproducers of ``directory`` (``*.bin``, each with a ``.txt`` naming its key) by key suffix.

    A note's first words are ``key afrg/<cell>/<suffix>:``; a note that names no key files the
    payload under the message class in its file name (``R2_PsdFrame_...``), by that class's
    usual key.
    """
    by_suffix: dict[str, list[tuple[str, bytes]]] = {}
    by_class = {cls.__name__: kind for kind, cls in message_types().items()}
    for path in sorted(directory.glob("*.bin")):
        note = path.with_suffix(".txt").read_text() if path.with_suffix(".txt").exists() else ""
        if note.startswith("key afrg/"):
            suffix = note.split(":", 1)[0].split("/", 2)[2]
        else:
            suffix = KIND_KEY_SUFFIX[by_class[path.name.split("_")[1]]]
        by_suffix.setdefault(suffix, []).append((path.name, path.read_bytes()))
    return by_suffix


#: The key (after ``afrg/<cell>/``) each input kind usually arrives on.
KIND_KEY_SUFFIX = {"audio_chunk": "audio/raw", "psd_frame": "audio/psd", "force_estimate": "force/estimate",
                   "wrench": "force/measured", "robot_state": "robot/state", "joint_command": "robot/command",
                   "process_truth": "process/truth", "job_request": "job/control", "job_status": "job/events",
                   "free_speed": "tool/free_speed"}


# ------------------------------------------------------------------------------------------------
# The campaign against live services


@dataclass
class KeyResult:
    """What one input of one service made of the payloads sent to it."""

    service: str
    key: str
    via: str
    sent: int
    received: int
    invalid: int
    dropped: int
    answered: int = 0  # queryables: replies that were a refusal that decodes
    unanswered: int = 0

    @property
    def exact(self) -> bool:
        """Every payload received and counted invalid once; every query answered with a refusal."""
        ok = self.received == self.invalid == self.sent and self.dropped == 0
        return ok and (self.via != "queryable" or (self.answered == self.sent and self.unanswered == 0))


@dataclass
class ServiceResult:
    name: str
    rss_before_kib: int
    rss_after_kib: int
    alive_after: bool
    exit_code: int | None
    stats_answered_during: int
    keys: list[KeyResult] = field(default_factory=list)


def service_argv(name: str, endpoint: str, cell: str, out_dir: Path) -> list[str]:
    """The command line of service ``name`` connected to ``endpoint`` in cell ``cell``."""
    common = ["--connect", endpoint, "--cell", cell]
    extra = {"robot_sim": [], "audio": ["--source", "sim"], "estimator": [],
             "controller": ["--feedback", "acoustic"],
             "robot_ur": ["--backend", "fake", "--set", 'time.mode="realtime"'],  # a real arm's clock
             "telemetry": ["--save", str(out_dir / f"{cell}.rrd")]}[name]
    return afrg_argv(name.replace("_", "-"), *common, *extra)


#: The services of a cell, each of which :func:`service_argv` runs alone on loopback.
SERVICES = ("robot_sim", "audio", "estimator", "controller", "robot_ur", "telemetry")


def rss_kib(pid: int) -> int:
    """Resident set size of process ``pid`` in KiB (0 if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _wait_for_inputs(session: zenoh.Session, keys: CellKeys, name: str, proc: ManagedProcess,
                     timeout_s: float) -> dict[str, dict]:
    """The service's inputs once its stats name at least one (it has started subscribing)."""
    found: dict[str, dict] = {}

    def ready() -> bool:
        if not proc.alive():
            raise RuntimeError(f"{name} exited ({proc.popen.returncode}):\n{proc.output()[-2000:]}")
        stats = query_stats(session, keys, name, timeout_s=1.0)
        if stats and stats.get("inputs"):
            found.update(stats["inputs"])
            return True
        return False

    if not wait_for(ready, timeout_s, 0.2):
        raise RuntimeError(f"{name} did not report its inputs within {timeout_s} s:\n{proc.output()[-2000:]}")
    return found


def _send_puts(session: zenoh.Session, key: str, payloads: Iterator[bytes], n: int, timeout_s: float) -> int:
    publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        if not wait_for(lambda: publisher.matching_status.matching, timeout_s, 0.05):
            raise RuntimeError(f"no subscriber matched {key} within {timeout_s} s")
        for _ in range(n):
            publisher.put(next(payloads))
    finally:
        publisher.undeclare()
    return n


def _send_queries(session: zenoh.Session, key: str, payloads: Iterator[bytes], n: int, timeout_s: float,
                  window: int = 16) -> tuple[int, int]:
    """Send ``n`` queries, ``window`` at a time; returns (answered with a fitting refusal, not answered)."""
    querier = session.declare_querier(key, timeout=timeout_s)
    answered = unanswered = 0
    try:
        if not wait_for(lambda: querier.matching_status.matching, timeout_s, 0.05):
            raise RuntimeError(f"no queryable matched {key} within {timeout_s} s")
        pending: list = []
        sent = 0
        while sent < n or pending:
            while sent < n and len(pending) < window:
                pending.append(querier.get(payload=next(payloads)))
                sent += 1
            replies = list(pending.pop(0))
            ok = [r.ok for r in replies if r.ok is not None]
            if len(ok) == 1 and _is_fitting_refusal(ok[0].payload.to_bytes()):
                answered += 1
            else:
                unanswered += 1
    finally:
        querier.undeclare()
    return answered, unanswered


def _is_fitting_refusal(payload: bytes) -> bool:
    """A job query's refusal (a refused JobStatus) or a model swap's (a ModelSwap not ok), with a reason."""
    try:
        reply = decode_any(payload)
    except MessageError:
        return False
    if isinstance(reply, JobStatus):
        return reply.state == "refused" and bool(reply.reason)
    return isinstance(reply, ModelSwap) and not reply.ok and bool(reply.reason)


def run_campaign(services: Sequence[str], n_per_key: int, out_dir: Path, *, seed: int = 0,
                 large_every: int = 2000, corpus: dict[str, list[tuple[str, bytes]]] | None = None,
                 start_timeout_s: float = 120.0, count_timeout_s: float = 120.0,
                 progress: Callable[[str], None] = lambda line: None) -> list[ServiceResult]:
    """Fuzz every input of every service in ``services`` and read back the counters.

    Parameters
    ----------
    services
        Names from :data:`SERVICES`; each runs in its own cell, all behind one router.
    n_per_key
        Malformed payloads per input (the reproducers of ``corpus`` for that key included).
    out_dir
        Where the processes' logs (and the telemetry recording) go.
    seed, large_every
        Passed to :class:`MalformedPayloads`.
    corpus
        Reproducers by key suffix (:func:`corpus_payloads`), sent first on their key.
    start_timeout_s, count_timeout_s
        How long a service may take to come up, and its counters to reach what was sent.
    progress
        Called with one line per step.

    Returns
    -------
    list of ServiceResult
        One per service, in order, with a :class:`KeyResult` per input.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ManagedProcess("router", afrg_argv("router", "--listen", endpoint), log_dir=out_dir)
    procs: dict[str, ManagedProcess] = {}
    session = None
    results: list[ServiceResult] = []
    try:
        if not wait_for(lambda: "router listening" in router.output() or not router.alive(), start_timeout_s):
            raise RuntimeError(f"the router did not start:\n{router.output()[-1500:]}")
        session = open_session(ZenohSettings(connect=[endpoint]))
        cells = {name: CellKeys(f"fuzz-{name.replace('_', '-')}") for name in services}
        for name in services:
            procs[name] = ManagedProcess(name, service_argv(name, endpoint, cells[name].cell, out_dir),
                                         log_dir=out_dir)
        for name in services:
            keys = cells[name]
            inputs = _wait_for_inputs(session, keys, name, procs[name], start_timeout_s)
            progress(f"{name}: inputs {sorted(inputs)}")
            result = ServiceResult(name, rss_kib(procs[name].pid), 0, True, None, 0)
            for key, what in sorted(inputs.items()):
                if "*" in key or "$" in key:
                    progress(f"{name}: {key} is a key expression, not a key: skipped")
                    continue
                if not what.get("kind"):  # Service.queryable: raw queries, no message to corrupt
                    progress(f"{name}: {key} answers raw queries (no message kind): skipped")
                    continue
                sent_first = [p for _, p in (corpus or {}).get(key.split("/", 2)[2], [])][:n_per_key]
                source = iter(MalformedPayloads(what["kind"], seed, large_every))
                payloads = _chain(sent_first, source)
                started = time.monotonic()
                if what["via"] == "queryable":
                    answered, unanswered = _send_queries(session, key, payloads, n_per_key, count_timeout_s)
                else:
                    answered = unanswered = 0
                    _send_puts(session, key, payloads, n_per_key, count_timeout_s)
                if query_stats(session, keys, name, timeout_s=5.0) is not None:
                    result.stats_answered_during += 1
                counters = _wait_for_count(session, keys, name, key, n_per_key, count_timeout_s)
                result.keys.append(KeyResult(name, key, what["via"], n_per_key, counters.get("received", 0),
                                             counters.get("invalid", 0), counters.get("dropped", 0),
                                             answered, unanswered))
                progress(f"{name}: {key}: {result.keys[-1]} in {time.monotonic() - started:.1f} s")
            result.rss_after_kib = rss_kib(procs[name].pid)
            result.alive_after = procs[name].alive()
            results.append(result)
        for name, result in zip(services, results):
            result.exit_code = procs[name].stop(timeout_s=20.0)
    finally:
        if session is not None:
            session.close()
        for proc in reversed(list(procs.values())):
            proc.stop(timeout_s=20.0)
        router.stop()
    return results


def _chain(first: Sequence[bytes], rest: Iterator[bytes]) -> Iterator[bytes]:
    yield from first
    yield from rest


def _wait_for_count(session: zenoh.Session, keys: CellKeys, name: str, key: str, n: int,
                    timeout_s: float) -> dict:
    """The key's counters once ``received`` reaches ``n`` and every received payload has been
    decided (counted invalid or dropped: a payload is counted received before it is decoded), or
    when the timeout passes (then the caller's exact check fails and shows the counters)."""
    counters: dict = {}

    def arrived() -> bool:
        stats = query_stats(session, keys, name, timeout_s=2.0)
        if stats is not None:
            counters.clear()
            counters.update(stats["keys"].get(key, {}))
        received = counters.get("received", 0)
        return received >= n and counters.get("invalid", 0) + counters.get("dropped", 0) >= received

    wait_for(arrived, timeout_s, 0.1)
    return counters
