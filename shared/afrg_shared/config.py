"""Typed configuration: TOML file, then environment, then command-line overrides.

A configuration is a (nested) dataclass whose fields declare their bounds with :func:`setting`.
:func:`load_config` merges the three layers and validates every field; an error names the field
by its dotted path, the offending value and the allowed range, e.g.::

    ConfigError: controller.target_force_n = -1.0 is out of range [0.0, 7.0]

Environment variables are ``AFRG_`` followed by the dotted path in upper case with dots turned
into underscores (``zenoh.connect`` -> ``AFRG_ZENOH_CONNECT``); lists are comma-separated.
Command-line overrides are ``path=value`` strings (``--set controller.target_force_n=3.5``)
whose value is parsed as a TOML value, falling back to a plain string.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

T = TypeVar("T")


#: Top-level tables of a cell config file, one per program.
SECTIONS = ("robot_sim", "robot_ur", "audio", "estimator", "controller", "telemetry", "stack", "dataset", "train",
            "record")


class ConfigError(ValueError):
    """A configuration value that is missing, of the wrong type or out of range."""


def setting(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
            choices: Sequence[Any] | None = None, default_factory: Any = dataclasses.MISSING,
            help: str = "") -> Any:
    """A config field with bounds (inclusive) or a set of allowed values."""
    meta = {"lo": lo, "hi": hi, "choices": tuple(choices) if choices is not None else None, "help": help}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def section(factory: Callable[[], Any]) -> Any:
    """A nested config section; ``factory`` (usually the section's class) makes its defaults."""
    return field(default_factory=factory)


# --------------------------------------------------------------------------------------------


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(path: str, value: Any, tp: Any, from_text: bool) -> Any:
    """Turn ``value`` into type ``tp`` or raise ConfigError naming ``path``."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or (from_text and value in ("", "none", "None")):
            return None
        return _coerce(path, value, args[0], from_text)
    if origin in (list, tuple):
        (item_tp, *_) = typing.get_args(tp) or (str,)
        if from_text and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} = {value!r} must be a list")
        items = [_coerce(f"{path}[{i}]", v, item_tp, from_text) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if from_text and isinstance(value, str):
            low = value.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
        if not isinstance(value, bool):
            raise ConfigError(f"{path} = {value!r} must be true or false")
        return value
    if tp is int:
        if from_text and isinstance(value, str):
            try:
                value = int(value.strip())
            except ValueError:
                raise ConfigError(f"{path} = {value!r} must be an integer") from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} = {value!r} must be an integer")
        return value
    if tp is float:
        if from_text and isinstance(value, str):
            try:
                value = float(value.strip())
            except ValueError:
                raise ConfigError(f"{path} = {value!r} must be a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} = {value!r} must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path} = {value!r} must be finite")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} = {value!r} must be a string")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{path} = {value!r} must be a path")
        return Path(value)
    raise ConfigError(f"{path}: unsupported config type {tp!r}")


def _check_bounds(path: str, value: Any, meta: Mapping[str, Any]) -> None:
    choices = meta.get("choices")
    if choices is not None and value is not None:
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if v not in choices:
                raise ConfigError(f"{path} = {v!r} is not one of {list(choices)}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is None and hi is None or value is None:
        return
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_s = "-inf" if lo is None else lo
            hi_s = "inf" if hi is None else hi
            raise ConfigError(f"{path} = {value!r} is out of range [{lo_s}, {hi_s}]")


def check_settings(obj: Any, prefix: str = "") -> None:
    """Check every :func:`setting` bound of a config dataclass instance, recursively.

    :func:`load_config` does this while loading; call it from ``__post_init__`` so that a
    dataclass constructed directly in code is held to the same bounds.
    """
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_settings(value, f"{path}.")
            continue
        _coerce(path, value, hints[f.name], from_text=False)  # type and finiteness
        _check_bounds(path, value, f.metadata)


def _build(cls: type[T], data: Mapping[str, Any], prefix: str, env: Mapping[str, str],
           env_prefix: str, defaults: Any = None) -> T:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        where = prefix.rstrip(".") or "top level"
        raise ConfigError(f"unknown setting {prefix}{unknown[0]} (in {where}; known: {sorted(names)})")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        env_name = f"{env_prefix}{f.name}".upper()
        if _is_dataclass_type(tp):
            if defaults is not None:
                sub_defaults = getattr(defaults, f.name)
            elif f.default_factory is not dataclasses.MISSING:
                sub_defaults = f.default_factory()
            else:
                sub_defaults = None
            kwargs[f.name] = _build(tp, data.get(f.name, {}), f"{path}.", env, f"{env_name}_",
                                    sub_defaults)
            continue
        if env_name in env:
            value = _coerce(f"{path} (from ${env_name})", env[env_name], tp, from_text=True)
        elif f.name in data:
            value = _coerce(path, data[f.name], tp, from_text=False)
        elif defaults is not None:
            value = getattr(defaults, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            raise ConfigError(f"{path} is required")
        _check_bounds(path, value, f.metadata)
        kwargs[f.name] = value
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {exc}") from None
    return obj


def deep_merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict:
    """``base`` with ``extra`` laid over it, tables merged key by key."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like section.field=value")
    path, raw = item.split("=", 1)
    keys = [k for k in path.strip().split(".") if k]
    if not keys:
        raise ConfigError(f"override {item!r} names no field")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return keys, value


def _merge(base: dict, keys: list[str], value: Any) -> None:
    node = base
    for k in keys[:-1]:
        nxt = node.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {'.'.join(keys)}: {k} is not a section")
        node = nxt
    node[keys[-1]] = value


def read_toml(path: str | os.PathLike) -> dict:
    """Read a TOML file with errors that name the file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None


def load_config(cls: type[T], *, file: str | os.PathLike | None = None,
                data: Mapping[str, Any] | None = None, overrides: Sequence[str] = (),
                env: Mapping[str, str] | None = None) -> T:
    """Build and validate a ``cls`` from a TOML file, the environment and overrides.

    Precedence, lowest first: field defaults, ``file``, ``data`` (merged table by table over the
    file), ``AFRG_*`` environment, ``overrides``. One file may configure the whole cell: top-level tables named in
    :data:`SECTIONS` that ``cls`` does not declare belong to other programs and are skipped.
    """
    merged: dict = read_toml(file) if file is not None else {}
    if data is not None:
        merged = deep_merge(merged, data)
    own = {f.name for f in dataclasses.fields(cls)}
    for name in SECTIONS:
        if name not in own:
            merged.pop(name, None)
    env = os.environ if env is None else env
    env_layer = {k: v for k, v in env.items() if k.startswith("AFRG_")}
    for item in overrides:
        keys, value = _parse_override(item)
        _merge(merged, keys, value)
        env_layer.pop("AFRG_" + "_".join(keys).upper(), None)  # the command line wins
    return _build(cls, merged, "", env_layer, "AFRG_")


def to_dict(cfg: Any) -> dict:
    """A plain dict of a config dataclass (for metadata and logs)."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        elif isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


# --------------------------------------------------------------------------------------------
# Settings shared by every service


#: How a process can join the Zenoh network (``zenoh.mode``).
ZENOH_MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the Zenoh network. Multicast scouting is off unless asked for."""

    mode: str = setting("peer", choices=ZENOH_MODES)
    connect: list[str] = setting(default_factory=list, help="endpoints, e.g. tcp/127.0.0.1:7447")
    listen: list[str] = setting(default_factory=list)
    multicast_scouting: bool = setting(False)

    def __post_init__(self) -> None:
        for name in ("connect", "listen"):
            for ep in getattr(self, name):
                proto, sep, addr = ep.partition("/")
                if not sep or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws") or not addr:
                    raise ConfigError(f"zenoh.{name} endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        if self.mode == "client" and self.listen:
            raise ConfigError("zenoh.listen: a client listens nowhere (it reaches everything through the router "
                              f"it connects to); drop {list(self.listen)} or use zenoh.mode = \"peer\"")
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.connect: a client needs the endpoint of a router to connect to")


@dataclass(frozen=True)
class TimeSettings:
    """Clock of the cell (SPEC §2 Time)."""

    mode: str = setting("lockstep", choices=("lockstep", "realtime"))
    control_rate_hz: float = setting(100.0, lo=1.0, hi=2000.0)
    # Lock-step is simulated time: a late message must not change the result, so the waits are
    # long; they only bound how long a dead peer can stall the cell.
    lockstep_timeout_s: float = setting(5.0, lo=0.001, hi=60.0,
                                        help="robot_sim waits this long for a tick's command")
    # Pipelined lock-step (docs/architecture.md): command i uses the feedback of tick i - 1, as a
    # real cell's does, so the estimator works on tick i while the simulator steps.
    feedback_delay_ticks: int = setting(0, lo=0, hi=1,
                                        help="lock-step: command i uses the force feedback of tick i - this")
    # Real time on a shared machine: the loop's processes must not wait behind batch work for a
    # core (docs/architecture.md, "Real time on a shared machine").
    realtime_priority: int = setting(0, lo=0, hi=99,
                                     help="real time: SCHED_FIFO priority of the service's threads "
                                          "(0: the normal scheduler; needs CAP_SYS_NICE, else a warning)")


@dataclass(frozen=True)
class RuntimeSettings:
    """What every service needs: its cell, the network and the clock."""

    cell: str = setting("cell0")
    zenoh: ZenohSettings = section(ZenohSettings)
    time: TimeSettings = section(TimeSettings)
    log_level: str = setting("INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    def __post_init__(self) -> None:
        from .keys import validate_name

        try:
            validate_name("cell", self.cell)
        except ValueError as exc:
            raise ConfigError(f"cell: {exc}") from None
