"""Force-control and estimation metrics, defined once for jobs, `afrg up` and the experiments.

The paper annotates rise time, overshoot and steady-state error on the measured force of a
grinding pass but does not define them; these are the definitions used everywhere here
(t = 0 at the start of the pass, i.e. contact detection; F the evaluated force; F* the target):

* steady-state window: from ``settle_s`` after the start to the end of the pass;
* ``steady_state_error_n`` = |mean(F over the window) − F*|; ``force_std_n`` = std(F) there;
  ``rmse_n`` = sqrt(mean((F − F*)²)) there; ``mean_force_n``; ``window_s`` its length;
* transient: from ``transient_start_s`` (default the start of the pass) to the window. Give
  the start of the approach when contact is detected from a lagging feedback (the acoustic
  estimate): the measured force may have risen before the controller saw contact;
* ``rise_time_s`` = time from the first sample ≥ 10 % of F* to the first ≥ 90 % of F* that
  the force then *holds* for ``rise_hold_s`` (0.1 s), from the start of the transient (NaN if
  F never does). The hold keeps the contact impact out: the spike of a touch-down may cross
  90 % for a few milliseconds and fall back, and whether one sample of it lands above the line
  depends on when the feedback happens to be sampled (lock-step and real time differed by
  0.5 s on the same job); the rise the controller produces is the one that stays;
* ``overshoot_pct`` = 100 · max(0, max(F̃) − F*) / F* over the transient,
  with F̃ a 5-sample moving average so that sensor noise alone does not count as overshoot;
* ``max_force_n`` over the transient and the pass.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct", "rmse_n",
                "mean_force_n", "max_force_n", "window_s")


def force_metrics(t_s: np.ndarray, force_n: np.ndarray, target_n: float, settle_s: float = 1.0,
                  start_s: float | None = None, end_s: float | None = None,
                  smooth_samples: int = 5, transient_start_s: float | None = None,
                  rise_hold_s: float = 0.1) -> dict[str, float]:
    """The metrics of one pass (see the module docstring).

    Parameters
    ----------
    t_s, force_n
        Increasing time stamps and the evaluated normal force, same length.
    target_n
        The set point F* (> 0).
    settle_s
        Transient excluded from the steady-state window, from the start of the pass.
    start_s, end_s
        The pass within the trace (default: all of it); ``t`` is measured from ``start_s``.
    transient_start_s
        Where the rise and the overshoot are looked for (default ``start_s``); may be earlier.
    rise_hold_s
        How long the force must stay at or above 90 % of F* for its crossing to end the rise.
    """
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if t.shape != f.shape:
        raise ValueError(f"t_s and force_n differ in shape: {t.shape} vs {f.shape}")
    if not target_n > 0:
        raise ValueError(f"target_n must be positive, got {target_n}")
    out = {name: math.nan for name in METRIC_NAMES}
    keep = np.ones(t.shape, dtype=bool)
    first_s = start_s if transient_start_s is None or start_s is None else min(start_s, transient_start_s)
    if first_s is not None:
        keep &= t >= first_s
    if end_s is not None:
        keep &= t <= end_s
    t, f = t[keep], f[keep]
    if t.size == 0:
        return out
    t = t - (t[0] if start_s is None else start_s)  # negative before the pass: the early transient
    out["max_force_n"] = float(f.max())
    window = t >= settle_s
    if window.sum() >= 2:
        fw = f[window]
        out["steady_state_error_n"] = float(abs(fw.mean() - target_n))
        out["force_std_n"] = float(fw.std())
        out["rmse_n"] = float(np.sqrt(np.mean((fw - target_n) ** 2)))
        out["mean_force_n"] = float(fw.mean())
        out["window_s"] = float(t[window][-1] - t[window][0])
    lo_hit = np.flatnonzero(f >= 0.1 * target_n)
    above = f >= 0.9 * target_n
    hi_hit, below = np.flatnonzero(above), np.flatnonzero(~above)
    if lo_hit.size and hi_hit.size:
        # the first sample below 90 % after each crossing: held if it comes rise_hold_s later (or never)
        fall_t = np.append(t[below], np.inf)[np.searchsorted(below, hi_hit)]
        held = np.flatnonzero(fall_t - t[hi_hit] >= rise_hold_s)
        if held.size:
            out["rise_time_s"] = float(t[hi_hit[held[0]]] - t[lo_hit[0]])
    transient = f[~window] if (~window).any() else f
    k = min(smooth_samples, transient.size)
    smooth = np.convolve(transient, np.ones(k) / k, mode="valid")
    out["overshoot_pct"] = float(100.0 * max(0.0, smooth.max() - target_n) / target_n)
    return out


def aggregate(per_pass: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over passes (NaNs ignored); ``max_force_n`` is the maximum."""
    out: dict[str, float] = {}
    for name in METRIC_NAMES:
        values = np.array([m[name] for m in per_pass if not math.isnan(m.get(name, math.nan))])
        if values.size:
            out[name] = float(values.max() if name == "max_force_n" else values.mean())
    return out


def rmse(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Root mean square error; NaN for no pairs."""
    e = np.asarray(estimate, dtype=float)
    r = np.asarray(reference, dtype=float)
    if e.shape != r.shape:
        raise ValueError(f"shapes differ: {e.shape} vs {r.shape}")
    if e.size == 0:
        return float("nan")
    return float(math.sqrt(np.mean((e - r) ** 2)))


def linearity_r2(x: np.ndarray, y: np.ndarray) -> float:
    """Coefficient of determination of a straight-line fit y ~ a x + b (1 = perfectly linear).

    For a depth profile along a line job, a near-constant depth is "near-linear" too: the fit
    is then flat and R² is dominated by noise, so also report the spread of the residuals.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size < 3:
        return float("nan")
    coef = np.polyfit(x, y, 1)
    resid = y - np.polyval(coef, x)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return float(1.0 - np.sum(resid**2) / ss_tot) if ss_tot > 0 else 1.0


def line_residual_mm(x: np.ndarray, depth_mm: np.ndarray) -> float:
    """Standard deviation (mm) of a depth profile around its best straight line."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(depth_mm, dtype=float)
    if x.size < 3:
        return float("nan")
    coef = np.polyfit(x, y, 1)
    return float(np.std(y - np.polyval(coef, x)))
