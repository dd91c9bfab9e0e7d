"""Estimate confidence: how far an estimate can be trusted, from what the estimator sees (no Zenoh).

Every estimate gets a confidence in [0, 1], the minimum of these checks on the newest PSD frame
(docs/estimator.md, "Confidence"):

* **audio gap** — the frame is flagged ``gap`` (or the tick jumped): 0; the stack refills first.
* **silence** — an all-zero or constant frame (an unplugged or muted microphone, a stopped tool;
  a min-max normalised frame of constant power is all zeros): 0, and it stays 0 for
  ``hold_frames`` frames after the last such frame, as long as the silent frame is still in what
  the estimator looks at (PSDRegNet's stack, the baseline's median).
* **no dominant in-band peak** — peak-to-floor ratio ``max / median`` of the frame: 1 at or above
  ``floor_ratio_high``, 0 at or below ``floor_ratio_low``, log-linear between (broadband noise
  or a tool line drowned in it).
* **peak outside the training range** — the dominant bin's frequency (parabolic sub-bin, as the
  baseline tracks it) inside ``peak_range_hz``: 1; beyond it, falling linearly to 0 at
  ``peak_margin_hz`` outside (a tool faster or slower than any the model was trained on).
* **out of distribution** — where the model file holds the training frames' per-bin mean and std:
  the mean squared z-score of the frame over the bins, 1 up to the training frames' 99.9th
  percentile ``ood_threshold``, 0 at 4x it (log-linear). Absent from older model files (the
  shipped one): the check is off there.
* **consistency with the speed drop** (PSDRegNet only, where the model file holds its record,
  :mod:`afrg_estimator.consistency`): the network's force against the force the frame's peak
  frequency implies on the baseline's fitted curve, ``ln|difference|`` averaged over the last
  second of estimates; 1 up to the training frames' 95th percentile, 0.5 at 2x it. The check
  that responds where an acoustic shift breaks the estimate (docs/estimator.md). It needs the
  network's output, so the estimator applies it after the forward pass
  (:meth:`ConfidenceTracker.rate_estimate`, :func:`rate_estimates` offline).

Clipping is visible only in the raw audio: it is not a check here (it shows in a frame only as
extra broadband power, which the peak-to-floor check sees when it is strong).

``confidence_reason`` names the weakest check when the confidence is below
``max(min_confidence, REASON_BELOW)``, else it is empty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from afrg_shared.spectrum import peak_frequencies

from .consistency import RECORD_KEY as CONSISTENCY_KEY
from .consistency import Consistency, RunningMean

#: Default ``estimator.min_confidence``: below it an estimate is published invalid. Nominal
#: held-out frames score 1.0 on every check but for rare frames; see docs/estimator.md.
DEFAULT_MIN_CONFIDENCE = 0.5
#: A reason is given when the confidence is below this (or below min_confidence).
REASON_BELOW = 0.5
#: The metadata key of a model file under which `afrg train` records what the checks need.
METADATA_KEY = "confidence"
#: Percentiles of the training frames' peak frequency taken as the range seen in training.
TRAINING_RANGE_PERCENTILES = (0.1, 99.9)
OOD_PERCENTILE = 99.9
OOD_ZERO_AT = 4.0  # the OOD score at this multiple of the threshold scores 0

CHECKS = ("gap", "silence", "peak_floor", "peak_range", "ood", "consistency")


@dataclass(frozen=True)
class ConfidenceRule:
    """The parameters of the checks (frequencies in Hz)."""

    f_start_hz: float
    df_hz: float
    peak_range_hz: tuple[float, float]
    range_source: str = "band"  # "training", "baseline curve" or "band": where the range came from
    peak_margin_hz: float = 10.0
    floor_ratio_low: float = 5.0
    floor_ratio_high: float = 30.0
    hold_frames: int = 1
    frame_mean: tuple[float, ...] | None = None
    frame_std: tuple[float, ...] | None = None
    ood_threshold: float | None = None
    consistency: Consistency | None = None

    def __post_init__(self) -> None:
        lo, hi = self.peak_range_hz
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"peak_range_hz must be finite with lo <= hi, got {self.peak_range_hz}")
        if not (0 < self.floor_ratio_low < self.floor_ratio_high) or self.peak_margin_hz <= 0 or self.hold_frames < 1:
            raise ValueError("need 0 < floor_ratio_low < floor_ratio_high, peak_margin_hz > 0, hold_frames >= 1")

    @property
    def has_ood(self) -> bool:
        return self.frame_mean is not None and self.frame_std is not None and bool(self.ood_threshold)

    def with_hold(self, hold_frames: int) -> "ConfidenceRule":
        from dataclasses import replace

        return replace(self, hold_frames=max(1, int(hold_frames)))


def ood_scores(frames: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Mean squared per-bin z-score of each frame against the training frames' statistics."""
    z = (np.asarray(frames, np.float64) - mean) / np.maximum(std, 1e-6)
    return np.mean(z * z, axis=1)


def frame_scores(rule: ConfidenceRule, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-check score in [0, 1] of each frame of ``(N, F)`` (gap and hold not applied), with the
    measured values under ``_ratio``, ``_peak_hz`` and ``_ood`` for the reasons."""
    x = np.asarray(frames, dtype=np.float64)
    n = len(x)
    if n == 0:
        return {name: np.zeros(0) for name in ("silence", "peak_floor", "peak_range", "ood", "_ratio", "_peak_hz",
                                               "_ood")}
    top, bottom = x.max(axis=1), x.min(axis=1)
    silent = ~(top - bottom > 1e-9)
    floor = np.maximum(np.median(x, axis=1), 1e-6 * np.maximum(top, 1e-12))
    ratio = np.where(silent, 1.0, top / np.where(floor > 0, floor, 1.0))
    lo_r, hi_r = math.log(rule.floor_ratio_low), math.log(rule.floor_ratio_high)
    peak_floor = np.clip((np.log(np.maximum(ratio, 1e-12)) - lo_r) / (hi_r - lo_r), 0.0, 1.0)
    f_peak = peak_frequencies(x, rule.f_start_hz, rule.df_hz)
    lo, hi = rule.peak_range_hz
    outside = np.maximum(lo - f_peak, 0.0) + np.maximum(f_peak - hi, 0.0)
    peak_range = np.clip(1.0 - outside / rule.peak_margin_hz, 0.0, 1.0)
    if rule.has_ood and len(rule.frame_mean) == x.shape[1]:
        ood = ood_scores(x, np.asarray(rule.frame_mean), np.asarray(rule.frame_std))
        q = float(rule.ood_threshold)
        ood_score = np.clip(1.0 - np.log(np.maximum(ood, q) / q) / math.log(OOD_ZERO_AT), 0.0, 1.0)
    else:
        ood = np.full(n, math.nan)
        ood_score = np.ones(n)
    return {"silence": np.where(silent, 0.0, 1.0), "peak_floor": np.where(silent, 0.0, peak_floor),
            "peak_range": np.where(silent, 1.0, peak_range), "ood": np.where(silent, 1.0, ood_score),
            "_ratio": ratio, "_peak_hz": f_peak, "_ood": ood}


def _reason(rule: ConfidenceRule, check: str, scores: Mapping[str, np.ndarray], i: int) -> str:
    if check == "gap":
        return "audio gap"
    if check == "silence":
        return "silent or constant frame (microphone or tool off?)"
    if check == "peak_floor":
        return f"no dominant in-band peak (peak/floor {scores['_ratio'][i]:.1f})"
    if check == "peak_range":
        lo, hi = rule.peak_range_hz
        return f"peak {scores['_peak_hz'][i]:.0f} Hz outside the {rule.range_source} range {lo:.0f}-{hi:.0f} Hz"
    if check == "ood":
        return f"out of distribution (score {scores['_ood'][i]:.1f} > {rule.ood_threshold:.1f})"
    return consistency_reason(rule.consistency, float(scores["_consistency"][i]))


def consistency_reason(check: Consistency, mean_log: float) -> str:
    return (f"estimate disagrees with the tool's speed drop ({math.exp(mean_log) - check.floor_n:.2f} N over "
            f"{check.smooth_frames} frames > {check.threshold_n - check.floor_n:.2f} N)")


def rate_frames(rule: ConfidenceRule, frames: np.ndarray, gap: np.ndarray | None = None, *,
                reason_below: float = REASON_BELOW) -> tuple[np.ndarray, list[str]]:
    """Confidence and reason of every frame of a recording fed in order (what
    :class:`ConfidenceTracker` gives frame by frame)."""
    n = len(frames)
    gap = np.zeros(n, bool) if gap is None else np.asarray(gap, bool)
    s = frame_scores(rule, frames)
    idx = np.arange(n)
    silent = s["silence"] < 1.0
    # a silent frame stays in view for hold_frames frames, unless a gap (a reset) intervenes
    last_silent = np.maximum.accumulate(np.where(silent, idx, -1)) if n else idx
    last_gap = np.maximum.accumulate(np.where(gap, idx, -1)) if n else idx
    held = (last_silent >= 0) & (idx - last_silent < rule.hold_frames) & (last_silent > last_gap)
    table = np.stack([np.where(gap, 0.0, 1.0), np.where(held, 0.0, 1.0), s["peak_floor"], s["peak_range"], s["ood"]],
                     axis=1) if n else np.zeros((0, len(CHECKS)))
    conf = table.min(axis=1) if n else np.zeros(0)
    weakest = table.argmin(axis=1) if n else np.zeros(0, int)
    reasons = [_reason(rule, CHECKS[weakest[i]], s, i) if conf[i] < reason_below else "" for i in range(n)]
    return conf, reasons


def rate_estimates(rule: ConfidenceRule, frames: np.ndarray, force_n: np.ndarray, has_estimate: np.ndarray,
                   confidence: np.ndarray) -> np.ndarray:
    """The confidence of a recording's estimates (``force_n`` where ``has_estimate``, in order)
    with the consistency check applied on top of :func:`rate_frames`' ``confidence`` (what
    :meth:`ConfidenceTracker.rate_estimate` gives estimate by estimate; unchanged without a
    consistency record)."""
    check = rule.consistency
    conf = np.asarray(confidence, np.float64)
    if check is None or not len(conf):
        return conf
    peak = peak_frequencies(np.asarray(frames, np.float64), rule.f_start_hz, rule.df_hz)
    avg = check.averaged(force_n, peak, has_estimate)
    return np.where(np.isfinite(avg), np.minimum(conf, check.score(np.nan_to_num(avg))), conf)


class ConfidenceTracker:
    """Streaming confidence: ``step(psd, gap) -> (confidence, reason)``."""

    def __init__(self, rule: ConfidenceRule, reason_below: float = REASON_BELOW) -> None:
        self.rule = rule
        self.reason_below = reason_below
        self.reset()

    def reset(self) -> None:
        self._since_silent = math.inf
        self._peak_hz = math.nan
        self._disagreement = None if self.rule.consistency is None else RunningMean(self.rule.consistency.smooth_frames)

    def step(self, psd: np.ndarray, gap: bool = False, scores: Mapping[str, np.ndarray] | None = None
             ) -> tuple[float, str]:
        """``scores``: this frame's :func:`frame_scores` (one row), when computed with others'."""
        if gap:
            self.reset()
            return 0.0, "audio gap"
        s = scores if scores is not None else frame_scores(self.rule, np.asarray(psd, dtype=np.float64)[None, :])
        self._since_silent = 0 if s["silence"][0] < 1.0 else self._since_silent + 1
        self._peak_hz = float(s["_peak_hz"][0])
        values = [1.0, 0.0 if self._since_silent < self.rule.hold_frames else 1.0,
                  float(s["peak_floor"][0]), float(s["peak_range"][0]), float(s["ood"][0])]
        k = int(np.argmin(values))
        conf = values[k]
        return conf, (_reason(self.rule, CHECKS[k], s, 0) if conf < self.reason_below else "")

    def rate_estimate(self, force_n: float, confidence: float, reason: str) -> tuple[float, str]:
        """The confidence and reason of the estimate ``force_n`` of the frame last stepped
        (rated ``confidence``, ``reason``), with the consistency check applied; a new rule
        (a hot swap) restarts its average."""
        check = self.rule.consistency
        if check is None or not math.isfinite(force_n):
            return confidence, reason
        if self._disagreement is None or self._disagreement.n != check.smooth_frames:
            self._disagreement = RunningMean(check.smooth_frames)
        mean_log = self._disagreement.push(check.log_disagreement_one(force_n, self._peak_hz))
        score = check.score_one(mean_log)
        if score >= confidence:
            return confidence, reason
        return score, (consistency_reason(check, mean_log) if score < self.reason_below else "")


def rule_from_bundle(bundle: Any, hold_frames: int = 1) -> ConfidenceRule:
    """The rule of a model file: the training range and frame statistics `afrg train` recorded
    in its metadata; for a model file without them (the shipped one) the range of the
    baseline's fitted frequency-force curve (its first and last knot), else the whole band."""
    enc = bundle.encoder_settings
    f_start, df = float(enc["f_start_hz"]), 1.0 / float(enc["window_s"])
    meta = (bundle.metadata or {}).get(METADATA_KEY) or {}
    if "peak_range_hz" in meta:
        lo, hi = (float(v) for v in meta["peak_range_hz"])
        source = "training"
    elif bundle.baseline and bundle.baseline.get("curve_freq_hz"):
        knots = [float(v) for v in bundle.baseline["curve_freq_hz"]]
        lo, hi = min(knots), max(knots)
        source = "baseline curve"
    else:
        lo, hi = f_start, f_start + (int(enc["n_bins"]) - 1) * df
        source = "band"
    ood = {}
    if meta.get("frame_mean") and meta.get("frame_std") and meta.get("ood_threshold"):
        ood = dict(frame_mean=tuple(float(v) for v in meta["frame_mean"]),
                   frame_std=tuple(float(v) for v in meta["frame_std"]), ood_threshold=float(meta["ood_threshold"]))
    # a calibrated model (afrg calibrate) moved the network's force, not the baseline curve the
    # check compares it with: off there until a calibration refits it (docs/estimator.md)
    if meta.get(CONSISTENCY_KEY) and not (bundle.metadata or {}).get("calibration"):
        ood["consistency"] = Consistency.from_dict(meta[CONSISTENCY_KEY])
    return ConfidenceRule(f_start_hz=f_start, df_hz=df, peak_range_hz=(lo, hi), range_source=source,
                          peak_margin_hz=df, hold_frames=hold_frames, **ood)


def training_record(frames: np.ndarray, f_start_hz: float, df_hz: float) -> dict:
    """What `afrg train` writes under ``metadata["confidence"]``: the range of the training
    frames' peak frequency (percentiles :data:`TRAINING_RANGE_PERCENTILES`), their per-bin mean
    and std and the 99.9th percentile of their OOD score."""
    x = np.asarray(frames, dtype=np.float64)
    live = x.max(axis=1) - x.min(axis=1) > 1e-9
    x = x[live] if live.any() else x
    f = peak_frequencies(x, f_start_hz, df_hz)
    lo, hi = np.percentile(f, TRAINING_RANGE_PERCENTILES)
    mean, std = x.mean(axis=0), x.std(axis=0)
    q = float(np.percentile(ood_scores(x, mean, std), OOD_PERCENTILE))
    return {"peak_range_hz": [float(lo), float(hi)], "range_percentiles": list(TRAINING_RANGE_PERCENTILES),
            "frame_mean": [float(v) for v in mean], "frame_std": [float(v) for v in std],
            "ood_threshold": q, "n_frames": int(len(x))}


__all__ = ["CHECKS", "DEFAULT_MIN_CONFIDENCE", "ConfidenceRule", "ConfidenceTracker", "METADATA_KEY", "frame_scores",
           "peak_frequencies", "rate_estimates", "rate_frames", "rule_from_bundle", "training_record"]
