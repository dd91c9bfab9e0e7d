"""The model file: one ``torch.save`` of a plain dict, loaded with ``weights_only=True``.

Contents (``format = "afrg-estimator-model"``, ``format_version = 1``)::

    state_dict         PSDRegNet weights (tensors only)
    label_mean_n       float, z-score mean of the training labels
    label_std_n        float, z-score std of the training labels
    encoder_settings   EncoderSettings.to_dict() of the encoder the frames came from
    n_bins, stack_len  input size of the network (35, 40)
    baseline           peak-tracking baseline fitted on the same data (dict of lists), or None
    output_map         optional: a monotone map of the network's force, knots {"x_n": [...], "y_n":
                       [...]} (linear between, flat beyond; ``afrg calibrate --set
                       calibrate.method="isotonic"``); absent or None: the force as it is
    metadata           seed, dataset fingerprint, final train/val losses, versions, ...;
                       ``confidence``: the training frames' peak-frequency range and per-bin
                       statistics the estimate confidence uses (afrg_estimator.confidence;
                       absent from older files such as the shipped model, which fall back to
                       their baseline's fitted frequency range);
                       ``free_speed``: present when the frames were encoded relative to the
                       tool's free-running speed (``afrg train --free-speed``), the
                       ``FreeSpeedSettings`` they were encoded with;
                       ``dataset_manifest``: the collection's ``collect.json`` (protocol, seed,
                       units per trial, simulator code version), when there was one;
                       ``calibration``: a calibrated model's method, base model SHA-256 and
                       calibration data fingerprint (afrg_estimator.calibrate)

A loaded bundle carries the file's SHA-256 (``sha256``; ``short_hash``, its first
``SHORT_HASH_LEN`` hex digits, is what every ``ForceEstimate`` of the model names).

``weights_only=True`` restricts unpickling to tensors and plain containers, so loading a model
file cannot execute code. A model trained with other encoder settings than the running
encoder's is refused with an error naming each differing field.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch

from .model import PSDRegNet

FORMAT_NAME = "afrg-estimator-model"
FORMAT_VERSION = 1
#: metadata key of the free-speed encoding a model was trained on (absent: plain frames)
FREE_SPEED_KEY = "free_speed"
#: hex digits of a model file's SHA-256 that name it in ForceEstimate.model
SHORT_HASH_LEN = 12


#: The model shipped with the package (package data), trained as docs/estimator.md describes.
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "psdregnet.pt"


class ModelFileError(ValueError):
    """A model file that cannot be loaded or does not fit the running encoder."""


def default_model_path() -> Path | None:
    """The shipped model file (the default of `afrg estimator`), or None if it is not installed."""
    return SHIPPED_MODEL if SHIPPED_MODEL.is_file() else None


def settings_dict(settings: Any) -> dict:
    """A plain dict from an ``EncoderSettings`` (via ``to_dict``) or a mapping."""
    if settings is None:
        raise ModelFileError("encoder settings are required")
    if hasattr(settings, "to_dict"):
        return dict(settings.to_dict())
    if isinstance(settings, Mapping):
        return dict(settings)
    raise ModelFileError(f"encoder settings must be EncoderSettings or a mapping, got {type(settings).__name__}")


def settings_differences(trained: Mapping[str, Any], running: Mapping[str, Any]) -> list[str]:
    """Human-readable differences ``field: model=... running=...`` (empty when equal)."""
    out = []
    for name in sorted(set(trained) | set(running)):
        a, b = trained.get(name, "<missing>"), running.get(name, "<missing>")
        same = a == b
        if not same and isinstance(a, (int, float)) and isinstance(b, (int, float)):
            same = math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
        if not same:
            out.append(f"{name}: model={a!r} running={b!r}")
    return out


@dataclass
class ModelBundle:
    """Everything a model file holds, with the network rebuilt and in eval mode."""

    net: PSDRegNet
    label_mean_n: float
    label_std_n: float
    encoder_settings: dict
    stack_len: int
    n_bins: int
    baseline: dict | None = None
    metadata: dict = field(default_factory=dict)
    path: Path | None = None
    output_map: dict | None = None
    sha256: str = ""

    @property
    def short_hash(self) -> str:
        """The first ``SHORT_HASH_LEN`` hex digits of the file's SHA-256 ("" if not from a file)."""
        return self.sha256[:SHORT_HASH_LEN]

    @property
    def free_speed(self) -> dict | None:
        """The free-speed settings the training frames were encoded with, or None (plain PSD)."""
        value = self.metadata.get(FREE_SPEED_KEY)
        return dict(value) if isinstance(value, Mapping) else None


def save_model(path: str | os.PathLike, net: PSDRegNet, *, label_mean_n: float, label_std_n: float,
               encoder_settings: Any, baseline: Mapping[str, Any] | None = None,
               metadata: Mapping[str, Any] | None = None, output_map: Mapping[str, Any] | None = None) -> Path:
    """Write a model file atomically (temp file + rename)."""
    if output_map is not None:
        _check_output_map(output_map, "output_map")
    if not (math.isfinite(label_mean_n) and math.isfinite(label_std_n) and label_std_n > 0):
        raise ModelFileError(f"label mean/std must be finite with std > 0, got {label_mean_n}, {label_std_n}")
    payload = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "label_mean_n": float(label_mean_n),
        "label_std_n": float(label_std_n),
        "encoder_settings": settings_dict(encoder_settings),
        "n_bins": int(net.n_bins),
        "stack_len": int(net.stack_len),
        "baseline": _plain(baseline) if baseline is not None else None,
        "metadata": _plain(metadata or {}),
        "output_map": _plain(output_map) if output_map is not None else None,
    }
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, p)
    return p


def _check_output_map(output_map: Any, where: str) -> None:
    """An output map is two equally long lists of finite floats, ``x_n`` strictly and ``y_n``
    weakly increasing; raise :class:`ModelFileError` naming what is wrong."""
    try:
        x = [float(v) for v in output_map["x_n"]]
        y = [float(v) for v in output_map["y_n"]]
    except (KeyError, TypeError, ValueError):
        raise ModelFileError(f"{where} must be a mapping with lists x_n and y_n of numbers") from None
    if not x or len(x) != len(y) or not all(map(math.isfinite, x + y)):
        raise ModelFileError(f"{where}: x_n and y_n must be non-empty, of one length, finite")
    if any(b <= a for a, b in zip(x, x[1:])) or any(b < a for a, b in zip(y, y[1:])):
        raise ModelFileError(f"{where}: x_n must increase strictly and y_n must not decrease")


def _plain(obj: Mapping[str, Any]) -> dict:
    """Only JSON types survive ``weights_only`` loading: convert (str subclasses, numpy scalars)."""
    return json.loads(json.dumps(dict(obj), default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def load_model(path: str | os.PathLike, running_encoder_settings: Any | None = None) -> ModelBundle:
    """Read a model file; with ``running_encoder_settings`` check they match the training ones.

    Raises
    ------
    ModelFileError
        Missing or unreadable file, wrong format, or encoder settings that differ (each
        differing field named).
    """
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"model file {p} does not exist")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"model file {p} cannot be read: {exc}") from None
    try:
        raw = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors of many kinds; weights_only refusals included
        raise ModelFileError(f"model file {p} cannot be loaded safely: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{p} is not an AFRG estimator model file")
    if raw.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(f"{p} has format version {raw.get('format_version')!r}, "
                             f"this code reads {FORMAT_VERSION}")
    trained = dict(raw["encoder_settings"])
    if running_encoder_settings is not None:
        diffs = settings_differences(trained, settings_dict(running_encoder_settings))
        if diffs:
            raise ModelFileError(f"model {p} was trained with other encoder settings than the running "
                                 f"encoder's: " + "; ".join(diffs))
    n_bins, stack_len = int(raw["n_bins"]), int(raw["stack_len"])
    if "n_bins" in trained and int(trained["n_bins"]) != n_bins:
        raise ModelFileError(f"{p}: network input has {n_bins} bins but its encoder settings say "
                             f"{trained['n_bins']}")
    net = PSDRegNet(n_bins=n_bins, stack_len=stack_len)
    try:
        net.load_state_dict(raw["state_dict"])
    except RuntimeError as exc:
        raise ModelFileError(f"{p}: weights do not fit PSDRegNet({n_bins}x{stack_len}): {exc}") from None
    net.eval()
    output_map = raw.get("output_map")
    if output_map is not None:
        _check_output_map(output_map, f"{p}: output_map")
    return ModelBundle(net=net, label_mean_n=float(raw["label_mean_n"]), label_std_n=float(raw["label_std_n"]),
                       encoder_settings=trained, stack_len=stack_len, n_bins=n_bins,
                       baseline=raw.get("baseline"), metadata=dict(raw.get("metadata") or {}), path=p,
                       output_map=dict(output_map) if output_map is not None else None,
                       sha256=hashlib.sha256(data).hexdigest())
