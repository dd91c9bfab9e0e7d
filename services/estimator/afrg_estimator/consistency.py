"""Consistency of PSDRegNet with the tool's speed drop: a confidence check on the estimate (no Zenoh).

Two readings of the same frame should agree: PSDRegNet's force, and the force the tool's
rotation frequency implies (the loaded motor slows down, the peak-tracking baseline's
frequency->force curve, fitted on the same training data and stored in the same model file).
Where an acoustic shift breaks the network (a heavy factory profile; docs/estimator.md,
"Confidence") the two drift apart, while on the training cell they stay within the training
spread. Per estimate:

    d = ln(|F_net - curve(f_peak)| + FLOOR_N)

with ``f_peak`` the frame's dominant peak (parabolic sub-bin, what the other checks use; no
jump gate or median: the average below does that), averaged over the last ``smooth_frames``
estimates since the last gap or reset (a geometric mean over 1 s at 100 Hz: a transient, a
contact or a step, does not trip it; a disagreement that lasts does). It is scored 1 up to
``threshold_n`` (``ln``-mean, newtons), the training frames' ``THRESHOLD_PERCENTILE``
percentile, falling log-linearly to 0 at ``ZERO_AT`` x it: 0.5, the default
``estimator.min_confidence``, at ``sqrt(ZERO_AT)`` x = 2x the threshold.

`afrg train` fits the threshold on the training frames (the network's in-sample estimates:
the paper protocol's train and validation losses are within 3 %, so in-sample is not
optimistic enough to matter) and stores it under ``metadata["confidence"]["consistency"]``;
``afrg model add-stats`` adds it to an existing model file from its training dataset.
Cost per estimate: one interpolation and a running sum (the peak is computed for the other
checks already).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

#: Estimates the disagreement is averaged over (1 s at 100 Hz).
SMOOTH_FRAMES = 100
#: Percentile of the training frames' averaged disagreement taken as the threshold.
THRESHOLD_PERCENTILE = 95.0
#: The averaged disagreement at this multiple of the threshold scores 0 (0.5 at its square root).
ZERO_AT = 4.0
#: Added to |difference| before the logarithm (N): differences below it count as agreement.
FLOOR_N = 0.05
#: metadata["confidence"] key of the record.
RECORD_KEY = "consistency"


def window_mean(values: np.ndarray, restart: np.ndarray | None, n: int) -> np.ndarray:
    """Mean of ``values`` over the last ``n`` entries, restarting at every ``restart`` entry
    (which itself is the first of its segment)."""
    v = np.asarray(values, np.float64)
    idx = np.arange(v.size)
    start = np.zeros(v.size, int) if restart is None else np.maximum.accumulate(np.where(restart, idx, 0))
    lo = np.maximum(start, idx - n + 1)
    c = np.concatenate([[0.0], np.cumsum(v)])
    return (c[idx + 1] - c[lo]) / (idx + 1 - lo)


class RunningMean:
    """Streaming :func:`window_mean`: ``push(value) -> mean of the last n``; ``reset()`` restarts."""

    def __init__(self, n: int) -> None:
        self.n = int(n)
        self._window: deque[float] = deque(maxlen=self.n)
        self._sum = 0.0

    def reset(self) -> None:
        self._window.clear()
        self._sum = 0.0

    def push(self, value: float) -> float:
        if len(self._window) == self._window.maxlen:
            self._sum -= self._window[0]
        self._window.append(value)
        self._sum += value
        return self._sum / len(self._window)


@dataclass(frozen=True, eq=False)
class Consistency:
    """The check's parameters: the frequency->force curve (knots, Hz and N, as the baseline's),
    the threshold (N, an ``ln``-mean), the estimates averaged over, and the fit's provenance."""

    curve_freq_hz: np.ndarray
    curve_force_n: np.ndarray
    threshold_n: float
    smooth_frames: int = SMOOTH_FRAMES
    zero_at: float = ZERO_AT
    floor_n: float = FLOOR_N
    percentile: float = THRESHOLD_PERCENTILE
    n_frames: int = 0

    def __post_init__(self) -> None:
        f = np.asarray(self.curve_freq_hz, np.float64)
        y = np.asarray(self.curve_force_n, np.float64)
        if f.ndim != 1 or f.size < 2 or f.shape != y.shape or not (np.isfinite(f).all() and np.isfinite(y).all()):
            raise ValueError(f"consistency: curve_freq_hz and curve_force_n must be finite, of one length >= 2, "
                             f"got {f.shape}, {y.shape}")
        if not (math.isfinite(self.threshold_n) and self.threshold_n > 0):
            raise ValueError(f"consistency.threshold_n must be finite and > 0, got {self.threshold_n}")
        if self.smooth_frames < 1 or not self.zero_at > 1 or not self.floor_n > 0:
            raise ValueError("consistency: smooth_frames >= 1, zero_at > 1 and floor_n > 0 needed, got "
                             f"{self.smooth_frames}, {self.zero_at}, {self.floor_n}")
        object.__setattr__(self, "curve_freq_hz", f)
        object.__setattr__(self, "curve_force_n", y)

    def log_disagreement(self, force_n, peak_hz):
        """``ln(|force - curve(peak)| + floor)`` per estimate."""
        return np.log(np.abs(np.asarray(force_n, np.float64) - np.interp(peak_hz, self.curve_freq_hz,
                                                                         self.curve_force_n)) + self.floor_n)

    def log_disagreement_one(self, force_n: float, peak_hz: float) -> float:
        """:meth:`log_disagreement` of one estimate, in plain floats (the per-frame path)."""
        return math.log(abs(force_n - float(np.interp(peak_hz, self.curve_freq_hz, self.curve_force_n))) + self.floor_n)

    def score_one(self, mean_log: float) -> float:
        """:meth:`score` of one averaged disagreement."""
        return min(1.0, max(0.0, 1.0 - (mean_log - math.log(self.threshold_n)) / math.log(self.zero_at)))

    def score(self, mean_log: np.ndarray) -> np.ndarray:
        """Score in [0, 1] of an averaged disagreement (``ln`` units)."""
        over = (np.asarray(mean_log, np.float64) - math.log(self.threshold_n)) / math.log(self.zero_at)
        return np.clip(1.0 - over, 0.0, 1.0)

    def averaged(self, force_n: np.ndarray, peak_hz: np.ndarray, has_estimate: np.ndarray) -> np.ndarray:
        """Offline: the averaged disagreement (``ln``) at every frame of a recording in order,
        over the estimates (``has_estimate``) since the last frame without one; NaN where none."""
        has = np.asarray(has_estimate, bool)
        out = np.full(has.size, math.nan)
        rows = np.flatnonzero(has)
        if rows.size:
            restart = np.ones(rows.size, bool)
            restart[1:] = np.diff(rows) != 1  # a run of estimates begins after every frame without one
            out[rows] = window_mean(self.log_disagreement(np.asarray(force_n)[rows], np.asarray(peak_hz)[rows]),
                                    restart, self.smooth_frames)
        return out

    def to_dict(self) -> dict:
        return {"curve_freq_hz": [float(v) for v in self.curve_freq_hz],
                "curve_force_n": [float(v) for v in self.curve_force_n], "threshold_n": float(self.threshold_n),
                "smooth_frames": int(self.smooth_frames), "zero_at": float(self.zero_at), "floor_n": float(self.floor_n),
                "percentile": float(self.percentile), "n_frames": int(self.n_frames)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Consistency":
        try:
            return cls(np.asarray(d["curve_freq_hz"], np.float64), np.asarray(d["curve_force_n"], np.float64),
                       float(d["threshold_n"]), int(d.get("smooth_frames", SMOOTH_FRAMES)),
                       float(d.get("zero_at", ZERO_AT)), float(d.get("floor_n", FLOOR_N)),
                       float(d.get("percentile", THRESHOLD_PERCENTILE)), int(d.get("n_frames", 0)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"consistency record is malformed: {exc!r}") from None


def fit_consistency(force_n: np.ndarray, peak_hz: np.ndarray, has_estimate: np.ndarray, curve_freq_hz, curve_force_n,
                    *, smooth_frames: int = SMOOTH_FRAMES, percentile: float = THRESHOLD_PERCENTILE) -> Consistency:
    """Fit the threshold on training frames in recording order (trials one after another, a
    frame without an estimate between them): the ``percentile`` of the averaged disagreement."""
    provisional = Consistency(np.asarray(curve_freq_hz), np.asarray(curve_force_n), 1.0, smooth_frames)
    avg = provisional.averaged(force_n, peak_hz, has_estimate)
    avg = avg[np.isfinite(avg)]
    if avg.size < smooth_frames:
        raise ValueError(f"consistency needs at least {smooth_frames} training estimates, got {avg.size}")
    return Consistency(provisional.curve_freq_hz, provisional.curve_force_n, float(np.exp(np.percentile(avg, percentile))),
                       smooth_frames, percentile=percentile, n_frames=int(avg.size))


__all__ = ["Consistency", "FLOOR_N", "RECORD_KEY", "RunningMean", "SMOOTH_FRAMES", "THRESHOLD_PERCENTILE", "ZERO_AT",
           "fit_consistency", "window_mean"]
