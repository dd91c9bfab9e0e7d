"""Typed messages of every AFRG stream.

Each message is a frozen dataclass whose fields carry a :class:`Spec` describing how the
field is encoded and what values are legal. On the wire every payload is a msgpack map with at
least ``v`` (schema version), ``kind``, ``seq`` and ``t``; numpy arrays travel as a map
``{"dtype": "<f4", "shape": [...], "data": <raw little-endian bytes>}``.

``Message.decode`` validates types, shapes, finiteness and ranges and raises only
:class:`MessageError`, whatever the bytes are, so a service can drop and count a bad payload
without special cases.

The field specs, the validation and the codec are in :mod:`afrg_shared.codec`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from .codec import (MAX_PAYLOAD_BYTES, MessageError, Spec, _generate, _unpack_map, array, boolean,
                    compiled_codec_enabled, f64, float_map, i64, text, unknown_kind_error)

__all__ = ["MAX_PAYLOAD_BYTES", "MessageError", "Spec", "Message", "array", "boolean", "compiled_codec_enabled",
           "decode_any", "f64", "float_map", "i64", "message_types", "text"]

M = TypeVar("M", bound="Message")


def _generated(cls: type) -> dict[str, Any]:
    """The generated functions of ``cls``, built on first use and installed as its methods."""
    gen = cls.__dict__.get("_afrg_generated")
    if gen is None:
        gen = _generate(cls)
        cls._afrg_generated = gen
        if cls is not Message:
            own = cls.__dict__.get("_afrg_own", frozenset())
            for attr, fn in _installed(gen).items():
                if attr not in own:  # a method the class body defines itself stays
                    setattr(cls, attr, fn)
    return gen


def _installed(gen: dict) -> dict[str, Any]:
    encode, to_dict, post_init = gen["encode"], gen["to_dict"], gen["post_init"]
    decode, from_map = gen["decode"], gen["from_map"]
    for fn, base in ((encode, Message.encode), (to_dict, Message.to_dict), (post_init, Message.__post_init__),
                     (decode, Message.decode), (from_map, Message._from_map)):
        fn.__doc__ = base.__doc__
    if "c_decode" in gen and compiled_codec_enabled():
        encode, decode = gen["c_encode"], gen["c_decode"]
    return {"encode": encode, "to_dict": to_dict, "__post_init__": post_init, "decode": staticmethod(decode),
            "_from_map": staticmethod(from_map)}


# --------------------------------------------------------------------------------------------
# Message base


_REGISTRY: dict[str, type["Message"]] = {}
#: Methods a class gets generated versions of (the base versions dispatch to them).
_DISPATCHED = ("encode", "to_dict", "__post_init__", "decode", "_from_map")


@dataclass(frozen=True, kw_only=True)
class Message:
    """Common header of every message: sequence number and timestamp (seconds).

    ``t`` is simulation time in lock-step mode and monotonic wall time in real-time mode.
    Constructing a message validates it, so an invalid message cannot be published either.
    Arrays of decoded messages are read-only (views of the payload, or of an aligned copy).
    """

    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    seq: int = i64(0, 2**63 - 1)
    t: float = f64(0.0, None)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls._afrg_own = frozenset(cls.__dict__)
        # Shadow the generated methods a parent class may have installed: they are the parent's.
        for attr in _DISPATCHED:
            if attr not in cls.__dict__:
                setattr(cls, attr, Message.__dict__[attr])
        if cls.KIND:
            _REGISTRY[cls.KIND] = cls

    def __post_init__(self) -> None:
        """Validate every field; raise MessageError (a message is valid or does not exist)."""
        _generated(type(self))["post_init"](self)

    def to_dict(self) -> dict[str, Any]:
        """The wire map: header, fields, arrays as ``{"dtype", "shape", "data"}`` maps."""
        return _generated(type(self))["to_dict"](self)

    def encode(self) -> bytes:
        """The msgpack payload of this message."""
        return _generated(type(self))["encode"](self)

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """Decode and validate ``payload`` as this message type; raise :class:`MessageError`."""
        return _generated(cls)["decode"](payload)

    @classmethod
    def _from_map(cls: type[M], raw: dict) -> M:
        """Validate an unpacked payload map as this message type; raise :class:`MessageError`."""
        return _generated(cls)["from_map"](raw)


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any registered kind (used by the telemetry bridge)."""
    cls = _kind_named_up_front(payload)
    if cls is not None:  # a canonical payload: its class's fast decoder
        try:
            return cls.decode(payload)
        except MessageError:
            pass  # another spelling, or invalid: the general path decides and words the error
    raw = _unpack_map(payload)
    kind = raw.get("kind")
    cls = _REGISTRY.get(kind) if type(kind) is str else None
    if cls is None:
        raise unknown_kind_error(kind)
    return cls._from_map(raw)


def _kind_named_up_front(payload: Any) -> type[Message] | None:
    """The registered class a payload names where canonical payloads name it (a hint only:
    whatever ``cls.decode`` accepts has that kind, so it is what the general path would give)."""
    if type(payload) is not bytes or len(payload) < 12:
        return None
    head = 3 if payload[0] == 0xDE else 1  # map16 (more than 15 fields) or fixmap header
    if payload[head:head + 2] != b"\xa1v" or payload[head + 3:head + 8] != b"\xa4kind":
        return None
    n = payload[head + 8] - 0xA0  # a fixstr
    start = head + 9
    return _REGISTRY.get(payload[start:start + n].decode("utf-8", "replace")) if 0 <= n <= 31 else None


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
    # share of the samples of the frame's newest hop at full scale (the ADC clipped); 0 from
    # producers that do not count
    clipped_fraction: float = f64(0.0, 1.0, default=0.0)


@dataclass(frozen=True, kw_only=True)
class ForceEstimate(Message):
    """Estimated normal force; ``valid`` is false until the estimator has a full frame stack, and
    whenever ``confidence`` is below the estimator's ``min_confidence`` (docs/estimator.md,
    "Confidence"). ``confidence_reason`` names the weakest check when the confidence is low
    ("" otherwise); producers that do not rate their estimates leave the defaults."""

    KIND: ClassVar[str] = "force_estimate"
    tick: int = i64(0, 2**63 - 1)
    force_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)
    estimator: str = text(max_len=64)
    valid: bool = boolean()
    frame_seq: int = i64(0, 2**63 - 1, default=0)
    confidence: float = f64(0.0, 1.0, default=1.0)
    confidence_reason: str = text(max_len=128, default="")
    # the model file the estimate came from: the first 12 hex digits of its SHA-256 ("" from a
    # producer that does not say: older ones, the fakes)
    model: str = text(max_len=16, default="")


@dataclass(frozen=True, kw_only=True)
class ModelSwap(Message):
    """Hot swap of the estimator's model (``afrg/<cell>/estimator/model``). As a request:
    ``model_path`` is the model file to load (on the estimator's host; empty: only report the
    model in use). As the reply: ``ok`` whether the estimator now runs ``model`` (short hash),
    ``previous`` the model it ran before, ``reason`` why a swap was refused (the old model stays);
    a status reply's ``model_path`` is the file of the model in use."""

    KIND: ClassVar[str] = "model_swap"
    model_path: str = text(max_len=4096, default="")
    ok: bool = boolean(default=False)
    model: str = text(max_len=16, default="")
    previous: str = text(max_len=16, default="")
    reason: str = text(max_len=1024, default="")


@dataclass(frozen=True, kw_only=True)
class FreeSpeed(Message):
    """The tool's free-running rotation frequency, measured in the air (audio service,
    docs/audio.md); ``t`` is when its last window ended, ``applied`` whether the PSD frames
    are encoded relative to it."""

    KIND: ClassVar[str] = "free_speed"
    hz: float = f64(0.0, 1e6)
    uncertainty_hz: float = f64(0.0, 1e6)
    windows: int = i64(1, 2**31 - 1)
    applied: bool = boolean(default=False)


@dataclass(frozen=True, kw_only=True)
class DiscState(Message):
    """The cutting disc's state as the disc-life tracker sees it from the audio alone (audio
    service, docs/audio.md "Disc life"): the friction work done since the last ``afrg disc
    replaced``, the predicted sharpness and friction coefficient, and the share of the disc's life
    used (1 = the sharpness the tracker's settings call worn out). ``replace`` rises once
    ``life_used`` reaches the configured threshold and stays up until the disc is replaced.
    ``mu_new`` is the model's μ of a new disc (a regulation on force scales by
    ``mu_new / mu_predicted``); ``tick`` is the control tick of the audio it last saw."""

    KIND: ClassVar[str] = "disc_state"
    tick: int = i64(0, 2**63 - 1)
    life_used: float = f64(0.0, 1e3)
    sharpness: float = f64(0.0, 1.0)
    mu_predicted: float = f64(0.0, 10.0)
    mu_new: float = f64(0.0, 10.0)
    friction_work_j: float = f64(0.0, None)
    replace: bool = boolean()
    material: str = text(max_len=64, default="")
    spectral_windows: int = i64(0, 2**63 - 1, default=0)  # spectral wear-indicator windows used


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
class ArmWrench(Message):
    """The arm's own estimate of the external wrench at the TCP, in the base (world) frame, from
    its joint torques or motor currents (robot_sim's model; a UR's ``getActualTCPForce``): coarse,
    newtons of noise and bias, but independent of the F/T sensor and of the audio.
    ``normal_force_n`` is the force pressing the tool into the work (the component along the
    surface normal of the force the work exerts on the tool)."""

    KIND: ClassVar[str] = "arm_wrench"
    tick: int = i64(0, 2**63 - 1)
    force_n: np.ndarray = array("<f8", (3,), lo=-MAX_FORCE_N, hi=MAX_FORCE_N)
    torque_nm: np.ndarray = array("<f8", (3,), lo=-1000.0, hi=1000.0)
    normal_force_n: float = f64(-MAX_FORCE_N, MAX_FORCE_N)
    source: str = text(max_len=64, default="")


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
    # the realistic cell's states (docs/robot_sim.md); defaults for producers that lack them
    supply_voltage_ratio: float = f64(0.0, 2.0, default=1.0)
    winding_temperature_c: float = f64(-100.0, 1000.0, default=25.0)
    disc_radius_m: float = f64(0.0, 1.0, default=0.0)
    wear_flat_fraction: float = f64(0.0, 1.0, default=0.0)
    loading: float = f64(0.0, 1.0, default=0.0)
    specific_energy_j_mm3: float = f64(0.0, 1e6, default=0.0)
    contact_fraction: float = f64(0.0, 1.0, default=0.0)


JOB_KINDS = ("fixed-point", "line", "trials", "calibrate")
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
    # 0: the target from contact on (the paper's "intermittent" mode); > 0: the target ramps
    # linearly from the contact threshold up to target_force_n over ramp_s ("continuous" mode)
    ramp_s: float = f64(0.0, 1e5, default=0.0)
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
