"""Force-control and estimation metrics, defined once for jobs, `afrg up` and the experiments.

Definitions (the paper annotates rise time, overshoot and steady-state error on the measured
force of a grinding run but does not define them; these are the usual step-response ones):

- **rise time**: from the first sample at or above 10 % of the target to the first at or above
  90 %, after the start of force control;
- **overshoot**: ``max(0, max(F) - F*) / F* * 100`` over the grind phase;
- **steady-state window**: from ``settle_s`` after the 90 % crossing to the end of the grind
  phase (so the transient is excluded);
- **steady-state error**: ``|mean(F) - F*|`` in that window; **force std**: ``std(F)`` there.
"""

from __future__ import annotations

import math

import numpy as np


def step_response_metrics(t_s: np.ndarray, force_n: np.ndarray, target_force_n: float,
                          start_s: float | None = None, end_s: float | None = None,
                          settle_s: float = 1.0) -> dict[str, float]:
    """Rise time, overshoot, steady-state error and std of a force trace.

    Parameters
    ----------
    t_s, force_n
        Time stamps and measured normal force, same length.
    target_force_n
        The set point F*.
    start_s, end_s
        The grind phase (force control active); default the whole trace.
    settle_s
        Time after the 90 % crossing excluded from the steady-state window.

    Returns
    -------
    dict
        ``rise_time_s``, ``overshoot_pct``, ``steady_state_error_n``, ``force_std_n``,
        ``steady_mean_n``, ``steady_window_s`` (NaN where undefined, e.g. the target was never
        reached).
    """
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if t.shape != f.shape:
        raise ValueError(f"t_s and force_n differ in shape: {t.shape} vs {f.shape}")
    if target_force_n <= 0:
        raise ValueError(f"target_force_n must be positive, got {target_force_n}")
    start = t[0] if start_s is None and t.size else (start_s or 0.0)
    end = t[-1] if end_s is None and t.size else (end_s if end_s is not None else 0.0)
    phase = (t >= start) & (t <= end)
    nan = float("nan")
    out = {"rise_time_s": nan, "overshoot_pct": nan, "steady_state_error_n": nan, "force_std_n": nan,
           "steady_mean_n": nan, "steady_window_s": 0.0}
    if not phase.any():
        return out
    tp, fp = t[phase], f[phase]
    out["overshoot_pct"] = float(max(0.0, fp.max() - target_force_n) / target_force_n * 100.0)
    above10 = np.flatnonzero(fp >= 0.1 * target_force_n)
    above90 = np.flatnonzero(fp >= 0.9 * target_force_n)
    if above10.size == 0 or above90.size == 0:
        return out
    t90 = tp[above90[0]]
    out["rise_time_s"] = float(t90 - tp[above10[0]])
    steady = tp >= t90 + settle_s
    if steady.sum() < 2:
        return out
    fs = fp[steady]
    out["steady_mean_n"] = float(fs.mean())
    out["steady_state_error_n"] = float(abs(fs.mean() - target_force_n))
    out["force_std_n"] = float(fs.std())
    out["steady_window_s"] = float(tp[steady][-1] - tp[steady][0])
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
