"""Typed messages of every AFRG stream and their msgpack codec.

Each message is a frozen dataclass whose fields carry a :class:`Spec` describing how the
field is encoded and what values are legal. On the wire every payload is a msgpack map with at
least ``v`` (schema version), ``kind``, ``seq`` and ``t``; numpy arrays travel as a map
``{"dtype": "<f4", "shape": [...], "data": <raw little-endian bytes>}``.

:func:`decode` validates types, shapes, finiteness and ranges and raises only
:class:`MessageError`, whatever the bytes are, so a service can drop and count a bad payload
without special cases.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, TypeVar

import msgpack
import numpy as np

#: Upper bound on any payload we accept, so a hostile peer cannot make us allocate gigabytes.
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024


class MessageError(ValueError):
    """A payload that does not decode or does not validate."""


# --------------------------------------------------------------------------------------------
# Field specs


@dataclass(frozen=True)
class Spec:
    """How one field is validated and encoded."""

    kind: str  # "float" | "int" | "bool" | "str" | "array" | "float_map"
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    max_len: int = 256
    dtype: str | None = None  # numpy dtype string, little-endian, e.g. "<f4"
    shape: tuple[int | None, ...] | None = None  # None entries are free dimensions
    max_items: int = 1 << 22
    optional: bool = False


def f64(lo: float | None = None, hi: float | None = None, default: Any = dataclasses.MISSING):
    return _field(Spec("float", lo, hi), default)


def i64(lo: int | None = 0, hi: int | None = None, default: Any = dataclasses.MISSING):
    return _field(Spec("int", lo, hi), default)


def boolean(default: Any = dataclasses.MISSING):
    return _field(Spec("bool"), default)


def text(choices: tuple[str, ...] | None = None, max_len: int = 256, default: Any = dataclasses.MISSING):
    return _field(Spec("str", choices=choices, max_len=max_len), default)


def array(dtype: str, shape: tuple[int | None, ...], lo: float | None = None, hi: float | None = None,
          max_items: int = 1 << 22, optional: bool = False, default: Any = dataclasses.MISSING):
    return _field(Spec("array", lo, hi, dtype=dtype, shape=shape, max_items=max_items,
                       optional=optional), default)


def float_map(default_factory=dict):
    return field(default_factory=default_factory, metadata={"spec": Spec("float_map")})


def _field(spec: Spec, default: Any):
    if default is dataclasses.MISSING:
        return field(metadata={"spec": spec})
    return field(default=default, metadata={"spec": spec})


def _fail(name: str, problem: str) -> MessageError:
    return MessageError(f"{name} {problem}")


def _range_text(spec: Spec) -> str:
    return f"[{'-inf' if spec.lo is None else spec.lo}, {'inf' if spec.hi is None else spec.hi}]"


def _compile_validator(name: str, spec: Spec, *, from_wire: bool) -> Callable[[Any], Any]:
    """A fast checker for one field: returns the canonical value or raises MessageError.

    Built once per message class: decoding is on every hot path of the cell, so the checks avoid
    per-call lookups and use Python-level tests for small arrays (numpy reductions cost µs each).
    """
    lo = -math.inf if spec.lo is None else float(spec.lo)
    hi = math.inf if spec.hi is None else float(spec.hi)
    kind = spec.kind

    if kind == "float":
        def check_float(x):
            tx = type(x)
            if tx is not float:
                if tx is bool or not isinstance(x, (int, float, np.floating, np.integer)):
                    raise _fail(name, f"must be a number, got {tx.__name__}")
                x = float(x)
            if not (lo <= x <= hi) or x - x != 0.0:  # also catches NaN and ±inf
                raise _fail(name, f"= {x!r} is not a finite number in {_range_text(spec)}")
            return x
        return check_float

    if kind == "int":
        def check_int(x):
            if type(x) is not int:
                if type(x) is bool or not isinstance(x, (int, np.integer)):
                    raise _fail(name, f"must be an integer, got {type(x).__name__}")
                x = int(x)
            if not (lo <= x <= hi):
                raise _fail(name, f"= {x!r} is out of range {_range_text(spec)}")
            return x
        return check_int

    if kind == "bool":
        def check_bool(x):
            if type(x) is not bool:
                if not isinstance(x, np.bool_):
                    raise _fail(name, f"must be a boolean, got {type(x).__name__}")
                x = bool(x)
            return x
        return check_bool

    if kind == "str":
        choices = frozenset(spec.choices) if spec.choices is not None else None
        max_len = spec.max_len

        def check_str(x):
            if type(x) is not str:
                raise _fail(name, f"must be a string, got {type(x).__name__}")
            if len(x) > max_len:
                raise _fail(name, f"is longer than {max_len} characters")
            if choices is not None and x not in choices:
                raise _fail(name, f"= {x!r} is not one of {list(spec.choices)}")
            return x
        return check_str

    if kind == "float_map":
        check_item = _compile_validator(name, Spec("float"), from_wire=from_wire)

        def check_map(x):
            if type(x) is not dict:
                raise _fail(name, "must be a map of names to numbers")
            if len(x) > 256:
                raise _fail(name, "has more than 256 entries")
            out = {}
            for k, v in x.items():
                if type(k) is not str or len(k) > 128:
                    raise _fail(name, "keys must be strings of at most 128 characters")
                out[k] = check_item(v)
            return out
        return check_map

    if kind == "array":
        dtype = np.dtype(spec.dtype)
        dtype_str = dtype.str
        itemsize = dtype.itemsize
        want_shape = spec.shape
        ndim = len(want_shape)
        max_items = spec.max_items
        is_float = dtype.kind == "f"
        shape_text = tuple("N" if d is None else d for d in want_shape)

        fixed_shape = None if any(d is None for d in want_shape) else list(want_shape)
        bounded = math.isfinite(lo) or math.isfinite(hi)

        def check_values(arr: np.ndarray) -> np.ndarray:
            n = arr.size
            if n > max_items:
                raise _fail(name, f"has {n} items, more than {max_items}")
            if n == 0:
                return arr
            if n <= 32:  # Python-level checks beat numpy's per-call overhead on tiny arrays
                values = arr.ravel().tolist()
                total = sum(values)
                if is_float and total - total != 0.0:  # NaN/Inf survive the sum
                    raise _fail(name, "contains NaN or Inf")
                if bounded and (min(values) < lo or max(values) > hi):
                    raise _fail(name, f"has values outside {_range_text(spec)}")
                return arr
            mn, mx = float(arr.min()), float(arr.max())
            if is_float and (mn - mn != 0.0 or mx - mx != 0.0):  # NaN propagates through min/max
                raise _fail(name, "contains NaN or Inf")
            if mn < lo or mx > hi:
                raise _fail(name, f"has values outside {_range_text(spec)}")
            return arr

        def check_shape(shape: tuple) -> None:
            if len(shape) != ndim or any(w is not None and w != g for w, g in zip(want_shape, shape)):
                raise _fail(name, f"must have shape {shape_text}, got {tuple(shape)}")

        if from_wire:
            def check_wire_array(raw):
                if raw is None and spec.optional:
                    return None
                if type(raw) is not dict or len(raw) != 3:
                    raise _fail(name, "must be an array map with dtype, shape and data")
                try:
                    rdtype, shape, data = raw["dtype"], raw["shape"], raw["data"]
                except KeyError:
                    raise _fail(name, "must be an array map with dtype, shape and data") from None
                if rdtype != dtype_str:
                    raise _fail(name, f"must have dtype {dtype_str}, got {rdtype!r}")
                if type(data) is not bytes:
                    raise _fail(name, "data must be bytes")
                if ndim == 1 and fixed_shape is None and type(shape) is list and len(shape) == 1 \
                        and type(shape[0]) is int and shape[0] >= 0:
                    pass  # the common free-length vector
                elif shape != fixed_shape:
                    if type(shape) is not list or not all(type(d) is int and 0 <= d <= max_items for d in shape):
                        raise _fail(name, f"has an invalid shape {shape!r}, expected {shape_text}")
                    check_shape(shape)
                count = math.prod(shape)
                if count > max_items:
                    raise _fail(name, f"has {count} items, more than {max_items}")
                if len(data) != count * itemsize:
                    raise _fail(name, f"has {len(data)} bytes of data, shape {shape} needs {count * itemsize}")
                arr = np.frombuffer(data, dtype=dtype)
                return check_values(arr if ndim == 1 else arr.reshape(shape))
            return check_wire_array

        def check_array(x):
            if x is None and spec.optional:
                return None
            if type(x) is not np.ndarray or x.dtype != dtype or not x.flags.c_contiguous:
                try:
                    x = np.ascontiguousarray(x, dtype=dtype)
                except (TypeError, ValueError) as exc:
                    raise _fail(name, f"is not convertible to a {dtype_str} array: {exc}") from None
            check_shape(x.shape)
            return check_values(x)
        return check_array

    raise AssertionError(f"unknown spec kind {kind}")


@dataclass(frozen=True)
class _Codec:
    """Per-class tables built once: field names, validators and which fields are arrays."""

    names: tuple[str, ...]
    allowed: frozenset
    required: frozenset
    defaults: dict
    wire: tuple[tuple[str, Callable[[Any], Any]], ...]
    local: tuple[tuple[str, Callable[[Any], Any]], ...]
    arrays: tuple[str, ...]


def _codec_of(cls: type) -> _Codec:
    codec = cls.__dict__.get("_codec")
    if codec is None:
        fields = dataclasses.fields(cls)
        defaults = {}
        required = set()
        for f in fields:
            if f.default is not dataclasses.MISSING:
                defaults[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                defaults[f.name] = f.default_factory
            else:
                required.add(f.name)
        codec = _Codec(
            names=tuple(f.name for f in fields),
            allowed=frozenset(f.name for f in fields) | {"v", "kind"},
            required=frozenset(required),
            defaults=defaults,
            wire=tuple((f.name, _compile_validator(f"{cls.KIND}.{f.name}", f.metadata["spec"], from_wire=True))
                       for f in fields),
            local=tuple((f.name, _compile_validator(f"{cls.KIND}.{f.name}", f.metadata["spec"], from_wire=False))
                        for f in fields),
            arrays=tuple(f.name for f in fields if f.metadata["spec"].kind == "array"),
        )
        cls._codec = codec
    return codec


# --------------------------------------------------------------------------------------------
# Message base


M = TypeVar("M", bound="Message")

_REGISTRY: dict[str, type["Message"]] = {}


@dataclass(frozen=True, kw_only=True)
class Message:
    """Common header of every message: sequence number and timestamp (seconds).

    ``t`` is simulation time in lock-step mode and monotonic wall time in real-time mode.
    Constructing a message validates it, so an invalid message cannot be published either.
    Arrays of decoded messages are read-only views of the payload.
    """

    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    seq: int = i64(0, 2**63 - 1)
    t: float = f64(0.0, None)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.KIND:
            _REGISTRY[cls.KIND] = cls

    def __post_init__(self) -> None:
        d = self.__dict__
        for name, check in _codec_of(type(self)).local:
            d[name] = check(d[name])

    def to_dict(self) -> dict[str, Any]:
        codec = _codec_of(type(self))
        out: dict[str, Any] = {"v": self.VERSION, "kind": self.KIND}
        out.update(self.__dict__)
        for name in codec.arrays:
            arr = out[name]
            if arr is not None:
                out[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
        return out

    def encode(self) -> bytes:
        return _packb(self.to_dict())

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """Decode and validate ``payload`` as this message type; raise :class:`MessageError`."""
        raw = _unpack_map(payload)
        if raw.get("kind") != cls.KIND:
            raise MessageError(f"expected a {cls.KIND!r} message, got kind {raw.get('kind')!r}")
        return cls._from_map(raw)

    @classmethod
    def _from_map(cls: type[M], raw: dict) -> M:
        version = raw.get("v")
        if version != cls.VERSION or type(version) is not int:
            raise MessageError(f"{cls.KIND}: unsupported schema version {version!r} (expected {cls.VERSION})")
        codec = _codec_of(cls)
        if not codec.allowed.issuperset(raw):
            unknown = sorted(map(str, set(raw) - codec.allowed))
            raise MessageError(f"{cls.KIND}: unknown fields {unknown}")
        values = {}
        for name, check in codec.wire:
            if name in raw:
                values[name] = check(raw[name])
            elif name in codec.required:
                raise MessageError(f"{cls.KIND}: missing field {name!r}")
            else:
                default = codec.defaults[name]
                values[name] = default() if callable(default) else default
        msg = object.__new__(cls)
        msg.__dict__.update(values)  # already validated: skip the frozen __init__
        return msg


def _packb(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)  # a shared Packer would not be thread-safe


def _unpack_map(payload: bytes | bytearray | memoryview) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, StackError, ...)
        raise MessageError(f"payload is not valid msgpack: {type(exc).__name__}") from None
    if type(raw) is not dict:
        raise MessageError(f"payload must be a msgpack map, got {type(raw).__name__}")
    return raw


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any registered kind (used by the telemetry bridge)."""
    raw = _unpack_map(payload)
    kind = raw.get("kind")
    cls = _REGISTRY.get(kind) if type(kind) is str else None
    if cls is None:
        raise MessageError(f"unknown message kind {kind!r}")
    return cls._from_map(raw)


def message_types() -> dict[str, type[Message]]:
    """All registered message classes by kind."""
    return dict(_REGISTRY)


# --------------------------------------------------------------------------------------------
# The streams of SPEC §2

MAX_FORCE_N = 1000.0  # far beyond the sensor range; just rejects garbage


@dataclass(frozen=True, kw_only=True)
class AudioChunk(Message):
    """Raw microphone samples (float, full scale ±1). ``t`` is the time of the first sample."""

    KIND: ClassVar[str] = "audio_chunk"
    tick: int = i64(0, 2**63 - 1, default=0)  # control tick it belongs to (lock-step); 0 for a live mic
    sample_rate_hz: int = i64(1000, 1_000_000)
    start_sample: int = i64(0, 2**63 - 1)  # index of samples[0] in the stream; reveals gaps
    samples: np.ndarray = array("<f4", (None,), lo=-1.0, hi=1.0, max_items=1 << 20)
    source: str = text(max_len=64, default="sim")


@dataclass(frozen=True, kw_only=True)
class PsdFrame(Message):
    """One min-max normalised PSD frame; ``t`` is the end of its window."""

    KIND: ClassVar[str] = "psd_frame"
    tick: int = i64(0, 2**63 - 1)
    f_start_hz: float = f64(0.0, 1e6)
    df_hz: float = f64(1e-3, 1e6)
    psd: np.ndarray = array("<f4", (None,), lo=0.0, hi=1.0, max_items=65536)
    gap: bool = boolean(default=False)  # audio was missing inside this frame's window


@dataclass(frozen=True, kw_only=True)
class ForceEstimate(Message):
    """Estimated normal force; ``valid`` is false until the estimator has a full frame stack."""

    KIND: ClassVar[str] = "force_estimate"
    tick: int = i64(0, 2**63 - 1)
    force_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)
    estimator: str = text(max_len=64)
    valid: bool = boolean()
    frame_seq: int = i64(0, 2**63 - 1, default=0)


@dataclass(frozen=True, kw_only=True)
class Wrench(Message):
    """F/T sensor wrench in the sensor (flange, ``tool0``) frame. Use ``normal_force_n`` for the
    force pressing the tool into the work: which flange axis carries it depends on the tool pose
    (in the simulated cell's grinding orientation it is flange -x)."""

    KIND: ClassVar[str] = "wrench"
    tick: int = i64(0, 2**63 - 1)
    force_n: np.ndarray = array("<f8", (3,), lo=-MAX_FORCE_N, hi=MAX_FORCE_N)
    torque_nm: np.ndarray = array("<f8", (3,), lo=-100.0, hi=100.0)
    normal_force_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)  # force pressing the tool into the work


@dataclass(frozen=True, kw_only=True)
class RobotState(Message):
    """Joint state and TCP pose (base frame) at one control tick."""

    KIND: ClassVar[str] = "robot_state"
    tick: int = i64(0, 2**63 - 1)
    q_rad: np.ndarray = array("<f8", (6,), lo=-4 * math.pi, hi=4 * math.pi)
    dq_rad_s: np.ndarray = array("<f8", (6,), lo=-10.0, hi=10.0)
    tcp_pos_m: np.ndarray = array("<f8", (3,), lo=-10.0, hi=10.0)
    tcp_quat_wxyz: np.ndarray = array("<f8", (4,), lo=-1.0 - 1e-9, hi=1.0 + 1e-9)


@dataclass(frozen=True, kw_only=True)
class JointCommand(Message):
    """Joint velocity command for the tick after ``tick``; ``safe_stop`` asks the driver to stop."""

    KIND: ClassVar[str] = "joint_command"
    tick: int = i64(0, 2**63 - 1)
    dq_rad_s: np.ndarray = array("<f8", (6,), lo=-10.0, hi=10.0)
    safe_stop: bool = boolean(default=False)


@dataclass(frozen=True, kw_only=True)
class ProcessTruth(Message):
    """Simulator-only ground truth of the grinding process."""

    KIND: ClassVar[str] = "process_truth"
    tick: int = i64(0, 2**63 - 1)
    tool_speed_rad_s: float = f64(-1e5, 1e5)
    mu: float = f64(0.0, 10.0)
    sharpness: float = f64(0.0, 1.0)
    fn_true_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)
    ft_true_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)
    in_contact: bool = boolean()
    removed_volume_mm3: float = f64(0.0, None)
    depth_x0_m: float = f64(-10.0, 10.0)  # world x (m) of the centre of depth_mm[0]
    depth_dx_m: float = f64(1e-7, 1.0)
    depth_mm: np.ndarray = array("<f4", (None,), lo=-1e3, hi=1e3, max_items=1 << 20)


JOB_KINDS = ("fixed-point", "line", "trials")
JOB_ACTIONS = ("start", "stop", "status")
FEEDBACK_SOURCES = ("acoustic", "baseline", "ft")


@dataclass(frozen=True, kw_only=True)
class JobRequest(Message):
    """Start, stop or query a grinding job. Semantic checks (force limit, points) are the
    controller's; the codec only guarantees well-formed, finite values."""

    KIND: ClassVar[str] = "job_request"
    action: str = text(choices=JOB_ACTIONS)
    job_id: str = text(max_len=64, default="")
    job: str = text(choices=JOB_KINDS, default="fixed-point")
    target_force_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N, default=3.0)
    duration_s: float = f64(0.0, 1e5, default=10.0)
    feed_rate_m_s: float = f64(0.0, 1.0, default=0.002)
    length_m: float = f64(0.0, 10.0, default=0.05)
    repetitions: int = i64(1, 10_000, default=1)
    points_m: np.ndarray = array("<f8", (None,), lo=-10.0, hi=10.0, max_items=1000, optional=True,
                                 default=None)


JOB_STATES = ("idle", "queued", "approach", "contact", "grind", "retract", "done", "failed",
              "refused", "stopped")


@dataclass(frozen=True, kw_only=True)
class JobStatus(Message):
    """State of a job (reply to a job request and periodic event)."""

    KIND: ClassVar[str] = "job_status"
    job_id: str = text(max_len=64)
    state: str = text(choices=JOB_STATES)
    reason: str = text(max_len=1024, default="")
    progress: float = f64(0.0, 1.0, default=0.0)
    metrics: dict = float_map()
