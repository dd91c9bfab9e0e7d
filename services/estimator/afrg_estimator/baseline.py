"""Peak-tracking baseline (Alatorre et al. 2020 / 2023): dominant PSD peak -> monotone curve -> force.

Per frame: the dominant in-band bin, refined to sub-bin precision by a parabola through the
peak and its two neighbours (on log power, which for a Hann-windowed tone is close to a
parabola). A jump gate holds the last accepted frequency when the new peak is farther than
``gate_hz`` from it (a noise line or a resonance winning one frame), and re-acquires after
``reacquire_frames`` rejected frames in a row (the tool really changed speed). The median of the
last ``median_frames`` accepted peaks is mapped to force by a monotone curve: isotonic
regression (pool-adjacent-violators, in numpy) of the measured force on the tracked frequency
over the training data, its direction taken from the data.

It has the streaming interface of :class:`afrg_estimator.core.PsdRegNetEstimator`
(``reset()``, ``step(psd, gap) -> Estimate``), so either is selectable wherever one is used.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from afrg_shared.spectrum import peak_frequency

from .confidence import DEFAULT_MIN_CONFIDENCE, REASON_BELOW, ConfidenceRule, ConfidenceTracker
from .core import FILLING_REASON, Estimate, gated


@dataclass(frozen=True)
class PeakTrackerParams:
    """Tracking parameters (frequencies in Hz)."""

    f_start_hz: float
    df_hz: float
    gate_hz: float = 40.0
    reacquire_frames: int = 10
    median_frames: int = 5
    subbin: bool = True

    def __post_init__(self) -> None:
        if not (self.df_hz > 0 and math.isfinite(self.f_start_hz)):
            raise ValueError(f"df_hz must be > 0 and f_start_hz finite, got {self.df_hz}, {self.f_start_hz}")
        if self.gate_hz <= 0 or self.reacquire_frames < 1 or self.median_frames < 1:
            raise ValueError("gate_hz must be > 0, reacquire_frames and median_frames >= 1")


class PeakTracker:
    """Streaming dominant-peak tracker with a jump gate and a median over accepted peaks."""

    def __init__(self, params: PeakTrackerParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._accepted: deque[float] = deque(maxlen=self.params.median_frames)
        self._last: float | None = None
        self._rejected = 0

    def step(self, psd: np.ndarray) -> float:
        """Tracked frequency after this frame."""
        p = self.params
        f = peak_frequency(psd, p.f_start_hz, p.df_hz, p.subbin)
        if self._last is None or abs(f - self._last) <= p.gate_hz or self._rejected + 1 >= p.reacquire_frames:
            if self._last is not None and abs(f - self._last) > p.gate_hz:
                self._accepted.clear()  # re-acquired: the old peaks describe another speed
            self._last = f
            self._rejected = 0
            self._accepted.append(f)
        else:
            self._rejected += 1
        return float(np.median(self._accepted))


def isotonic_fit(x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None,
                 increasing: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Weighted isotonic regression by pool-adjacent-violators.

    Returns knots ``(x_knot, y_knot)`` (block-weighted means, ``x`` increasing) of a monotone
    piecewise-linear curve.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=float)
    if x.shape != y.shape or x.shape != w.shape or x.ndim != 1 or x.size == 0:
        raise ValueError("x, y and weights must be 1-D of the same non-zero length")
    order = np.argsort(x, kind="stable")
    x, y, w = x[order], y[order], w[order]
    sign = 1.0 if increasing else -1.0
    ys = sign * y
    # blocks as stacks of (weight, weighted y sum, weighted x sum)
    bw: list[float] = []
    by: list[float] = []
    bx: list[float] = []
    for xi, yi, wi in zip(x, ys, w):
        bw.append(wi)
        by.append(wi * yi)
        bx.append(wi * xi)
        while len(bw) > 1 and by[-2] / bw[-2] > by[-1] / bw[-1]:
            wsum = bw[-2] + bw[-1]
            ysum = by[-2] + by[-1]
            xsum = bx[-2] + bx[-1]
            del bw[-1], by[-1], bx[-1]
            bw[-1], by[-1], bx[-1] = wsum, ysum, xsum
    bw_a = np.asarray(bw)
    return np.asarray(bx) / bw_a, sign * np.asarray(by) / bw_a


@dataclass
class FrequencyForceCurve:
    """Monotone map from tracked peak frequency to normal force (clamped at the ends)."""

    freq_hz: np.ndarray
    force_n: np.ndarray

    def __call__(self, f_hz: float | np.ndarray) -> float | np.ndarray:
        return np.interp(f_hz, self.freq_hz, self.force_n)

    @classmethod
    def fit(cls, freq_hz: np.ndarray, force_n: np.ndarray, bin_hz: float) -> "FrequencyForceCurve":
        """Fit on (tracked frequency, measured force) pairs; pre-binned at ``bin_hz``."""
        freq_hz = np.asarray(freq_hz, dtype=float)
        force_n = np.asarray(force_n, dtype=float)
        if freq_hz.size < 2:
            raise ValueError("need at least two (frequency, force) pairs to fit the curve")
        bins = np.round(freq_hz / bin_hz).astype(np.int64)
        uniq, inv, counts = np.unique(bins, return_inverse=True, return_counts=True)
        f_mean = np.bincount(inv, weights=freq_hz) / counts
        y_mean = np.bincount(inv, weights=force_n) / counts
        # force falls as the loaded tool slows down, but let the data decide the direction
        increasing = np.cov(freq_hz, force_n)[0, 1] >= 0 if freq_hz.std() > 0 else True
        fx, fy = isotonic_fit(f_mean, y_mean, counts.astype(float), increasing=bool(increasing))
        if fx.size == 1:
            fx, fy = np.array([fx[0], fx[0] + bin_hz]), np.array([fy[0], fy[0]])
        return cls(fx, fy)


class PeakTrackingEstimator:
    """The baseline as a streaming estimator: ``step(psd, gap) -> Estimate``.

    Invalid after a reset or a gap until ``min_frames`` frames have been tracked, and when the
    confidence (:mod:`afrg_estimator.confidence`; by default the range of its own curve, a silent
    frame held for the median) is below ``min_confidence``.
    """

    name = "baseline"

    def __init__(self, params: PeakTrackerParams, curve: FrequencyForceCurve, min_frames: int = 1) -> None:
        self.params = params
        self.curve = curve
        self.min_frames = max(1, int(min_frames))
        self.tracker = PeakTracker(params)
        self._seen = 0
        self._last_tick: int | None = None
        knots = np.asarray(curve.freq_hz, float)
        self.set_confidence(ConfidenceRule(f_start_hz=params.f_start_hz, df_hz=params.df_hz,
                                           peak_range_hz=(float(knots.min()), float(knots.max())),
                                           range_source="baseline curve", peak_margin_hz=params.df_hz,
                                           hold_frames=params.median_frames), DEFAULT_MIN_CONFIDENCE)

    def set_confidence(self, rule: ConfidenceRule, min_confidence: float) -> None:
        """Use ``rule`` for the confidence; below ``min_confidence`` an estimate is invalid."""
        self.confidence_rule = rule
        self.min_confidence = float(min_confidence)
        self._confidence = ConfidenceTracker(rule, max(REASON_BELOW, self.min_confidence))

    def reset(self) -> None:
        self.tracker.reset()
        self._seen = 0
        self._last_tick = None
        self._confidence.reset()

    def step(self, psd: np.ndarray, gap: bool = False, tick: int | None = None) -> Estimate:
        psd = np.asarray(psd, dtype=np.float32)
        if psd.ndim != 1 or not np.all(np.isfinite(psd)):
            raise ValueError(f"a PSD frame must be a finite 1-D array, got shape {psd.shape}")
        # a missed or repeated tick breaks the sequence like a gap, but this frame itself is good
        jumped = tick is not None and self._last_tick is not None and tick != self._last_tick + 1
        if gap or jumped:
            self.reset()
        self._last_tick = tick
        if gap:
            self._confidence.step(psd, gap=True)
            return Estimate(0.0, False, 0.0, "audio gap")
        conf, reason = self._confidence.step(psd)
        f = self.tracker.step(psd)
        self._seen += 1
        if self._seen < self.min_frames:
            return Estimate(0.0, False, 0.0, FILLING_REASON)
        return gated(float(self.curve(f)), conf, reason, self.min_confidence)

    # ---------------------------------------------------------------- persistence

    def to_dict(self) -> dict:
        return {"params": asdict(self.params), "curve_freq_hz": [float(v) for v in self.curve.freq_hz],
                "curve_force_n": [float(v) for v in self.curve.force_n], "min_frames": self.min_frames}

    @classmethod
    def from_dict(cls, d: dict) -> "PeakTrackingEstimator":
        try:
            params = PeakTrackerParams(**d["params"])
            curve = FrequencyForceCurve(np.asarray(d["curve_freq_hz"], float), np.asarray(d["curve_force_n"], float))
            return cls(params, curve, int(d.get("min_frames", 1)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"invalid baseline description in the model file: {exc}") from None


def tracked_frequencies(frames: np.ndarray, params: PeakTrackerParams) -> np.ndarray:
    """Run the tracker over consecutive frames of one trial; frequency after each frame."""
    tracker = PeakTracker(params)
    return np.array([tracker.step(f) for f in frames], dtype=float)


def fit_baseline(stacks, params: PeakTrackerParams, which: np.ndarray | None = None) -> PeakTrackingEstimator:
    """Fit the baseline on the same data as PSDRegNet.

    ``stacks`` is a :class:`~afrg_estimator.stacks.StackSet`; ``which`` selects the stacks
    (e.g. the training split) whose (tracked frequency at the stack's last frame, label) pairs
    fit the curve. Tracking runs over each trial's frames in order, as it would live.
    """
    which = np.arange(len(stacks)) if which is None else np.asarray(which)
    freq = np.empty(len(stacks))
    for t in np.unique(stacks.trial_of_stack):
        start, stop = stacks.trial_frame_range(int(t))
        tracked = tracked_frequencies(stacks.frames[start:stop], params)
        mine = np.nonzero(stacks.trial_of_stack == t)[0]
        freq[mine] = tracked[stacks.end_index[mine] - start]
    curve = FrequencyForceCurve.fit(freq[which], stacks.labels_n[which], bin_hz=params.df_hz / 10.0)
    return PeakTrackingEstimator(params, curve)
