"""Force-control metrics of one grinding pass (the paper's closed-loop figures).

Definitions (t = 0 at contact detection, F = the evaluated normal force, F* = the target):

* steady-state window: from ``settle_s`` after contact to the start of the retract;
* ``steady_state_error_n`` = |mean(F over the window) − F*|;
* ``force_std_n`` = standard deviation of F over the window;
* ``rise_time_s`` = time from the first sample ≥ 10 % of F* to the first sample ≥ 90 % of F*
  (NaN if F never reaches 90 %);
* ``overshoot_pct`` = 100 · max(0, max(F̃) − F*) / F* over the transient [contact, window
  start], with F̃ a 5-sample moving average so that sensor noise alone does not count as
  overshoot;
* ``rmse_n`` = sqrt(mean((F − F*)²)) over the window; ``max_force_n`` over the whole pass.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct", "rmse_n",
                "mean_force_n", "max_force_n", "window_s")


def force_metrics(t_s: np.ndarray, force_n: np.ndarray, target_n: float, settle_s: float) -> dict[str, float]:
    """Metrics of one pass; ``t_s`` relative to contact detection, increasing."""
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(force_n, dtype=float)
    out = {name: math.nan for name in METRIC_NAMES}
    if t.size == 0:
        return out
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
    hi_hit = np.flatnonzero(f >= 0.9 * target_n)
    if lo_hit.size and hi_hit.size:
        out["rise_time_s"] = float(t[hi_hit[0]] - t[lo_hit[0]])
    transient = f[~window] if (~window).any() else f
    if transient.size:
        k = min(5, transient.size)
        smooth = np.convolve(transient, np.ones(k) / k, mode="valid")
        out["overshoot_pct"] = float(100.0 * max(0.0, smooth.max() - target_n) / target_n)
    return out


def aggregate(per_pass: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over passes (NaNs ignored); max_force_n is the maximum."""
    out: dict[str, float] = {}
    for name in METRIC_NAMES:
        values = np.array([m[name] for m in per_pass if not math.isnan(m.get(name, math.nan))])
        if values.size:
            out[name] = float(values.max() if name == "max_force_n" else values.mean())
    return out
