"""`afrg calibrate`: adapt a trained model to a new cell from a minute of F/T-labelled grinding.

A model trained on one cell reads another cell's disc batch, tool unit, mains or factory with an
error that is mostly a force scale and an offset of its own (docs/estimator.md, "Shift suites"):
the sound carries the load torque, mu F_n, and mu differs per disc. A short recording of the new
cell with an F/T sensor (the ``calibrate`` job, ``afrg grind calibrate``, recorded by
``afrg dataset record``) fixes that without retraining. Methods (``calibrate.method``):

* ``affine``: ``force = (estimate - d) / c`` with ``estimate = c * force + d`` fitted by least
  squares over every labelled stack (regressing the estimate on the force, not the force on the
  estimate: see below); folded exactly into the model file's label mean and std, so the file
  format, the service and the network are those of any model file;
* ``isotonic``: the same inverse regression, monotone and piecewise linear: the estimate's mean
  over quantile bins of the force, made monotone by weighted pool-adjacent-violators, inverted;
  stored as the model file's ``output_map`` (linear between knots, flat beyond);
* ``head``: the fully connected head fine-tuned (convolutions, BatchNorm statistics and temporal
  mask frozen, pulled towards the base weights by ``head_anchor``) on the recording's stacks;
* ``mask_head``: the temporal mask and the head fine-tuned, the convolutions frozen;
* ``head_isotonic``: ``head``, then ``isotonic`` on the fine-tuned network's output.

Why the estimate is regressed on the force: a map fitted the other way, the force's mean given
a noisy estimate, pulls every estimate towards the mean force *of the recording* (regression to
the mean). The calibration job spans 1-7 N, production grinds at 2-4 N, so such a map reads
production forces high: measured +0.26 N of bias on the nominal realistic cell for the forward
affine fit, +0.45 N for the forward isotonic one, against -0.05 N inverted
(docs/estimator.md, "Calibration").

The choice and its measurements: docs/estimator.md, "Calibration". The recording is refused,
with a reason naming what is missing, when it holds less than ``min_contact_s`` in contact or its
in-contact forces do not reach down to ``force_low_n`` and up to ``force_high_n`` (within
``coverage_tolerance_n``). No Zenoh here; the model file records the base model's SHA-256, the
calibration data's fingerprint and the method (``metadata["calibration"]``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from afrg_shared.config import ConfigError, check_settings, section, setting

from .modelfile import ModelBundle, load_model, save_model
from .stacks import StackSet

METHODS = ("affine", "isotonic", "head", "mask_head", "head_isotonic")
#: metadata key of a calibrated model file
CALIBRATION_KEY = "calibration"


class CalibrationRefused(ValueError):
    """A recording that cannot calibrate a model; the message says what is missing."""


@dataclass(frozen=True)
class CalibrateSettings:
    """The ``[calibrate]`` section of ``afrg calibrate``."""

    method: str = setting("isotonic", choices=METHODS, help="see afrg_estimator.calibrate; isotonic measured best")
    min_contact_s: float = setting(30.0, lo=1.0, hi=3600.0,
                                   help="refuse a recording with less labelled time in contact than this")
    force_low_n: float = setting(1.0, lo=0.0, hi=50.0, help="the recording must reach down to this force")
    force_high_n: float = setting(7.0, lo=0.1, hi=50.0, help="... and up to this force")
    coverage_tolerance_n: float = setting(0.5, lo=0.0, hi=10.0,
                                          help="how far inside the range the recording's extremes may stay")
    contact_threshold_n: float = setting(0.5, lo=0.01, hi=10.0, help="a stack above this is in contact")
    isotonic_bins: int = setting(40, lo=2, hi=10_000, help="isotonic: quantile bins of the force")
    epochs: int = setting(10, lo=1, hi=10_000, help="head, mask_head: passes over the recording")
    learning_rate: float = setting(1e-3, lo=1e-7, hi=1.0, help="head, mask_head: Adam learning rate")
    head_anchor: float = setting(1e-2, lo=0.0, hi=1e6,
                                 help="head, mask_head: weight of the squared distance to the base weights")
    batch_size: int = setting(128, lo=2, hi=65_536)
    mask_head_stride: int = setting(4, lo=1, hi=1000,
                                    help="mask_head: every k-th stack (backpropagation through the convolutions)")
    seed: int = setting(0, lo=0, hi=2**31 - 1)

    def __post_init__(self) -> None:
        check_settings(self, "calibrate.")
        if self.force_high_n <= self.force_low_n:
            raise ConfigError(f"calibrate.force_high_n = {self.force_high_n} must exceed calibrate.force_low_n = "
                              f"{self.force_low_n}")


@dataclass(frozen=True)
class CalibrateConfig:
    calibrate: CalibrateSettings = section(CalibrateSettings)


@dataclass
class CalibrationResult:
    """What :func:`calibrate_bundle` made: the network, its label scale, the output map and the record."""

    net: nn.Module
    label_mean_n: float
    label_std_n: float
    output_map: dict | None
    record: dict


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (a model file's identity)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_recording(labels_n: np.ndarray, frame_rate_hz: float, settings: CalibrateSettings) -> dict:
    """Refuse (:class:`CalibrationRefused`) a recording too short or not covering the force range;
    else its coverage: seconds in contact and the 1st / 99th percentile of the in-contact force."""
    labels_n = np.asarray(labels_n, float)
    contact = labels_n[labels_n > settings.contact_threshold_n]
    contact_s = contact.size / frame_rate_hz
    if contact_s < settings.min_contact_s:
        raise CalibrationRefused(
            f"the recording is too short: {contact_s:.1f} s labelled in contact (F/T force above "
            f"{settings.contact_threshold_n:g} N), a calibration needs at least calibrate.min_contact_s = "
            f"{settings.min_contact_s:g} s; record a full calibration job (afrg grind calibrate)")
    lo, hi = (float(v) for v in np.percentile(contact, [1.0, 99.0]))
    missing = []
    if lo > settings.force_low_n + settings.coverage_tolerance_n:
        missing.append(f"nothing below {lo:.2f} N (needs down to {settings.force_low_n:g} N)")
    if hi < settings.force_high_n - settings.coverage_tolerance_n:
        missing.append(f"nothing above {hi:.2f} N (needs up to {settings.force_high_n:g} N)")
    if missing:
        raise CalibrationRefused(
            f"the recording does not cover {settings.force_low_n:g}-{settings.force_high_n:g} N (within "
            f"{settings.coverage_tolerance_n:g} N): " + " and ".join(missing)
            + "; its 1st-99th percentile in contact is " + f"{lo:.2f}-{hi:.2f} N")
    return {"contact_s": contact_s, "force_p1_n": lo, "force_p99_n": hi, "n_stacks": int(labels_n.size)}


def head_input(net: nn.Module, stacks: StackSet, batch: int = 512) -> torch.Tensor:
    """``(N, 512)``: the input of the network's fully connected head for every stack (one pass of
    the fused convolutions, :meth:`FusedPSDRegNet.features`)."""
    from .model import FusedPSDRegNet

    fused = FusedPSDRegNet(net)
    with torch.inference_mode():
        return torch.cat([fused.features(torch.from_numpy(stacks.gather(np.arange(i, min(i + batch, len(stacks)))))
                                         .unsqueeze(1).contiguous(memory_format=torch.channels_last))
                          for i in range(0, len(stacks), batch)]) if len(stacks) else torch.zeros(0, 512)


def head_z(head: nn.Module, features: torch.Tensor) -> np.ndarray:
    """The head's z-scored output (eval mode: no dropout) on :func:`head_input`'s features."""
    was = head.training
    head.eval()
    with torch.inference_mode():
        out = head(features).squeeze(1).double().numpy()
    head.train(was)
    return out


def network_z(net: nn.Module, stacks: StackSet, batch: int = 512) -> np.ndarray:
    """The network's z-scored output for every stack (the eager module, mask and all)."""
    out = np.zeros(len(stacks))
    net.eval()
    with torch.inference_mode():
        for i in range(0, len(stacks), batch):
            sel = np.arange(i, min(i + batch, len(stacks)))
            out[sel] = net(torch.from_numpy(stacks.gather(sel))).double().numpy()
    return out


def fit_affine(estimate_n: np.ndarray, labels_n: np.ndarray) -> tuple[float, float]:
    """``(a, b)`` of ``force = a * estimate + b``, the inverse of ``estimate = c * force + d``
    fitted by least squares (the estimate regressed on the force). Raises
    :class:`CalibrationRefused` when the estimate does not rise with the force."""
    c, d = np.polyfit(np.asarray(labels_n, float), np.asarray(estimate_n, float), 1)
    if not c > 1e-6:
        raise CalibrationRefused(f"the base model's estimate does not rise with the force on this recording "
                                 f"(slope {c:.3g}): it cannot be calibrated, only retrained")
    return float(1.0 / c), float(-d / c)


def fit_isotonic(estimate_n: np.ndarray, labels_n: np.ndarray, bins: int) -> dict:
    """A monotone increasing map ``estimate -> force`` as knots ``{"x_n", "y_n"}``: the estimate's
    mean over quantile bins of the force, made monotone in the force by weighted PAV, inverted
    (blocks of one estimate merged). Raises :class:`CalibrationRefused` if fewer than two knots
    remain (an estimate that does not rise with the force)."""
    from .baseline import isotonic_fit

    x, y = np.asarray(labels_n, float), np.asarray(estimate_n, float)
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, bins + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, max(edges.size - 2, 0))
    counts = np.bincount(which, minlength=max(edges.size - 1, 1))
    used = counts > 0
    force = np.bincount(which, x, minlength=counts.size)[used] / counts[used]
    estimate = np.bincount(which, y, minlength=counts.size)[used] / counts[used]
    kf, ke = isotonic_fit(force, estimate, counts[used].astype(float))  # force -> estimate, monotone
    knots_e = np.unique(ke)  # pooled blocks share one estimate: keep one knot
    knots_f = np.array([kf[ke == v].mean() for v in knots_e])
    if knots_e.size < 2:
        raise CalibrationRefused("the base model's estimate does not rise with the force on this recording: "
                                 "it cannot be calibrated, only retrained")
    return {"x_n": [float(v) for v in knots_e], "y_n": [float(v) for v in np.maximum.accumulate(knots_f)]}


def apply_output_map(force_n: np.ndarray, output_map: dict | None) -> np.ndarray:
    """The map of :func:`fit_isotonic` applied to estimates (linear between knots, flat beyond)."""
    if not output_map:
        return np.asarray(force_n, float)
    return np.interp(force_n, output_map["x_n"], output_map["y_n"])


def finetune(bundle: ModelBundle, stacks: StackSet, settings: CalibrateSettings, *, train_mask: bool,
             features: torch.Tensor | None = None,
             on_step: Callable[[], None] | None = None) -> tuple[nn.Module, list[float]]:
    """A copy of the bundle's network with its head (and with ``train_mask`` its temporal mask)
    fine-tuned on ``stacks`` (labels z-scored with the base's scale); BatchNorm statistics and the
    convolutions stay frozen. ``features``: the stacks' :func:`head_input` (head only), if already
    computed. Returns the network and the loss of every epoch."""
    import copy

    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    net = copy.deepcopy(bundle.net)
    for p in net.parameters():
        p.requires_grad_(False)
    trained = list(net.head.parameters()) + ([net.mask.weight] if train_mask else [])
    for p in trained:
        p.requires_grad_(True)
    anchors = [p.detach().clone() for p in trained]
    z = ((stacks.labels_n.astype(np.float64) - bundle.label_mean_n) / bundle.label_std_n).astype(np.float32)
    index = np.arange(0, len(stacks), settings.mask_head_stride if train_mask else 1)
    if not train_mask and features is None:  # the head's input does not change: compute it once
        features = head_input(net, stacks)
    optimiser = torch.optim.Adam(trained, lr=settings.learning_rate)
    losses = []
    for _ in range(settings.epochs):
        net.eval()
        net.head.train()  # dropout as in training; BatchNorm keeps its statistics
        order = rng.permutation(index.size)
        total = 0.0
        for b in range(0, order.size, settings.batch_size):
            sel = order[b : b + settings.batch_size]
            if train_mask:
                x = torch.from_numpy(stacks.gather(index[sel]))
                out = net.head(net.features(net.mask(x.unsqueeze(1)))).squeeze(1)
            else:
                out = net.head(features[index[sel]]).squeeze(1)
            loss = torch.mean((out - torch.from_numpy(z[index[sel]])) ** 2)
            anchor = sum(((p - a) ** 2).sum() for p, a in zip(trained, anchors))
            optimiser.zero_grad(set_to_none=True)
            (loss + settings.head_anchor * anchor).backward()
            optimiser.step()
            total += loss.item() * sel.size
        losses.append(total / max(order.size, 1))
        if on_step is not None:
            on_step()
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), losses


def calibrate_bundle(bundle: ModelBundle, stacks: StackSet, frame_rate_hz: float,
                     settings: CalibrateSettings = CalibrateSettings(), *, progress: bool = True) -> CalibrationResult:
    """Calibrate ``bundle`` on the labelled ``stacks`` of a recording of the new cell."""
    started = time.perf_counter()
    coverage = check_recording(stacks.labels_n, frame_rate_hz, settings)
    method = settings.method
    tuned = method in ("head", "mask_head", "head_isotonic")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=2 + (settings.epochs if tuned else 0), unit="step", desc=f"calibrate ({method})",
                   dynamic_ncols=True)
    tick = (lambda: bar.update(1)) if bar is not None else None
    try:
        labels = stacks.labels_n.astype(np.float64)
        features = head_input(bundle.net, stacks)  # the one pass of the convolutions (but mask_head's)
        before = head_z(bundle.net.head, features) * bundle.label_std_n + bundle.label_mean_n
        if tick:
            tick()
        net, mean, std, output_map, extra = bundle.net, bundle.label_mean_n, bundle.label_std_n, None, {}
        after = before
        if tuned:
            mask = method == "mask_head"
            net, losses = finetune(bundle, stacks, settings, train_mask=mask, features=None if mask else features,
                                   on_step=tick)
            extra["epoch_losses"] = losses
            after = (network_z(net, stacks) if mask else head_z(net.head, features)) * std + mean
        if method == "affine":
            a, b = fit_affine(after, labels)
            mean, std = a * mean + b, a * std  # a * (z * std + mean) + b, exactly
            after = a * after + b
            extra.update(a=a, b=b)
        elif method in ("isotonic", "head_isotonic"):
            output_map = fit_isotonic(after, labels, settings.isotonic_bins)
            after = apply_output_map(after, output_map)
            extra["knots"] = len(output_map["x_n"])
        if tick:
            tick()
    finally:
        if bar is not None:
            bar.close()
    rmse = lambda e: float(np.sqrt(np.mean((e - labels) ** 2)))  # noqa: E731
    record = {"method": method, "data_fingerprint": stacks.fingerprint(), **coverage,
              "fit_rmse_before_n": rmse(before), "fit_rmse_after_n": rmse(after),
              "settings": dataclasses.asdict(settings), "seconds": time.perf_counter() - started,
              "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}
    return CalibrationResult(net, float(mean), float(std), output_map, record)


def calibrate_file(base_path: str | os.PathLike, dataset_path: str | os.PathLike, out_path: str | os.PathLike,
                   settings: CalibrateSettings = CalibrateSettings(), *, progress: bool = True) -> tuple[Path, dict]:
    """`afrg calibrate`: read the base model and the recording, calibrate, write the model file.
    Returns its path and ``metadata["calibration"]``."""
    from afrg_audio.encoder import EncoderSettings

    from .evaluate import model_free_speed
    from .train import stacks_from_dataset

    started = time.perf_counter()
    bundle = load_model(base_path)
    encoder = EncoderSettings.from_dict(bundle.encoder_settings)
    stacks = stacks_from_dataset(dataset_path, encoder, bundle.stack_len, model_free_speed(bundle))
    if len(stacks) == 0:
        raise CalibrationRefused(f"{dataset_path} holds no labelled stacks (no F/T force beside the audio)")
    result = calibrate_bundle(bundle, stacks, float(encoder.control_rate_hz), settings, progress=progress)
    base_meta = dict(bundle.metadata)
    base_meta.pop(CALIBRATION_KEY, None)
    record = {**result.record, "base_model_sha256": file_sha256(base_path), "base_model_path": str(base_path),
              "base_calibration": bundle.metadata.get(CALIBRATION_KEY), "dataset_path": str(dataset_path),
              "n_trials": len(stacks.trial_names), "seconds": time.perf_counter() - started}
    path = save_model(out_path, result.net, label_mean_n=result.label_mean_n, label_std_n=result.label_std_n,
                      encoder_settings=bundle.encoder_settings, baseline=bundle.baseline,
                      metadata={**base_meta, CALIBRATION_KEY: record}, output_map=result.output_map)
    return path, record


def format_record(record: dict[str, Any]) -> str:
    return (f"{record['method']}: {record['contact_s']:.1f} s in contact, {record['force_p1_n']:.2f}-"
            f"{record['force_p99_n']:.2f} N; fit RMSE on the recording {record['fit_rmse_before_n']:.3f} -> "
            f"{record['fit_rmse_after_n']:.3f} N" + (f" (a = {record['a']:.4f}, b = {record['b']:+.4f} N)"
                                                      if "a" in record else "")
            + f"; {record['seconds']:.1f} s")


__all__ = ["head_input", "head_z", "network_z", "METHODS", "CalibrateSettings", "CalibrateConfig", "CalibrationRefused", "CalibrationResult",
           "check_recording", "calibrate_bundle", "calibrate_file", "fit_affine", "fit_isotonic",
           "apply_output_map", "finetune", "file_sha256", "format_record"]
