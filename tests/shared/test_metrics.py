"""Step-response and estimation metrics against analytically known traces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afrg_shared.metrics import line_residual_mm, linearity_r2, rmse, force_metrics


def test_first_order_rise_time_is_tau_ln9_with_no_overshoot():
    tau = 0.2
    t = np.arange(0, 10, 1e-3)
    m = force_metrics(t, 3.0 * (1 - np.exp(-t / tau)), 3.0)
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9), abs=2e-3)
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["steady_state_error_n"] < 1e-3


def test_underdamped_overshoot_matches_the_second_order_formula():
    zeta, wn = 0.3, 10.0
    t = np.arange(0, 10, 1e-4)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    m = force_metrics(t, 4.0 * y, 4.0)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert m["overshoot_pct"] == pytest.approx(expected, rel=1e-3)


def test_steady_state_error_and_std_come_from_the_window_after_settling():
    # the step sits at t = 1 s, so the 1 s settling excludes none of the steady part
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.01)
    f = np.where(t < 1.0, 0.0, 3.1) + rng.normal(0, 0.05, t.size)
    m = force_metrics(t, f, 3.0, settle_s=1.0)
    assert m["steady_state_error_n"] == pytest.approx(0.1, abs=0.01)
    assert m["force_std_n"] == pytest.approx(0.05, abs=0.005)
    assert m["window_s"] == pytest.approx(19.0, abs=0.05)
    assert m["max_force_n"] == pytest.approx(f.max())


def test_never_reaching_the_target_leaves_rise_time_undefined():
    t = np.linspace(0, 5, 500)
    m = force_metrics(t, np.full_like(t, 1.0), 3.0)
    assert math.isnan(m["rise_time_s"])
    assert m["steady_state_error_n"] == pytest.approx(2.0)


def test_a_pass_inside_a_longer_trace_is_measured_from_its_start():
    t = np.arange(0, 30, 0.01)
    f = np.where((t >= 10) & (t <= 20), 2.0, 0.0)
    m = force_metrics(t, f, 2.0, settle_s=1.0, start_s=10.0, end_s=20.0)
    assert m["steady_state_error_n"] == pytest.approx(0.0, abs=1e-12)
    assert m["window_s"] == pytest.approx(9.0, abs=0.02)
    assert m["rise_time_s"] == pytest.approx(0.0, abs=1e-12)


def test_a_rise_before_late_contact_detection_is_measured_from_the_transient_start():
    """Contact seen 0.5 s late (lagging feedback): from the pass start the force is already up."""
    t = np.arange(0, 20, 0.01)
    f = np.clip((t - 5.0) / 0.4, 0.0, 1.0) * 3.0  # physical contact at 5 s, 3 N by 5.4 s
    late = force_metrics(t, f, 3.0, settle_s=1.0, start_s=5.5, end_s=15.0)
    assert late["rise_time_s"] == pytest.approx(0.0, abs=1e-12)
    m = force_metrics(t, f, 3.0, settle_s=1.0, start_s=5.5, end_s=15.0, transient_start_s=2.0)
    assert m["rise_time_s"] == pytest.approx(0.8 * 0.4, abs=0.011)
    assert m["steady_state_error_n"] == late["steady_state_error_n"] == pytest.approx(0.0, abs=1e-12)
    assert m["window_s"] == late["window_s"]


def test_sensor_noise_alone_is_not_overshoot():
    rng = np.random.default_rng(3)
    t = np.arange(0, 5, 0.002)
    f = 3.0 * (1 - np.exp(-t / 0.1)) + rng.normal(0, 0.05, t.size)
    raw = force_metrics(t, f, 3.0, smooth_samples=1)["overshoot_pct"]
    smoothed = force_metrics(t, f, 3.0)["overshoot_pct"]
    assert smoothed < 3.0 < raw


def test_rmse_and_linearity():
    assert rmse(np.array([1.0, 2.0]), np.array([1.0, 4.0])) == pytest.approx(math.sqrt(2))
    x = np.linspace(0, 0.05, 100)
    assert linearity_r2(x, 0.2 + 3 * x) == pytest.approx(1.0)
    assert line_residual_mm(x, 0.2 + 3 * x) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        rmse(np.zeros(2), np.zeros(3))


def test_a_contact_spike_that_falls_back_does_not_end_the_rise():
    """A 20 ms touch-down spike over 90 % of F*, then the real rise: the rise ends where the
    force stays, whichever sample of the spike the feedback happened to catch."""
    t = np.arange(0, 5, 0.002)
    rise = 3.0 * np.clip((t - 0.1) / 0.5, 0.0, 1.0)  # 0 -> 3 N from 0.1 s to 0.6 s
    spike = np.where((t >= 0.1) & (t < 0.12), 3.5, 0.0)
    m = force_metrics(t, np.maximum(rise, spike), 3.0)
    assert m["rise_time_s"] == pytest.approx(0.8 * 0.5 + 0.05, abs=0.005)  # from the spike's 10 % to 90 % held
    assert force_metrics(t, np.maximum(rise, spike), 3.0, rise_hold_s=0.0)["rise_time_s"] < 0.01  # the old rule
    # a crossing the force holds to the end of a short trace still counts
    short = t < 0.65
    assert math.isfinite(force_metrics(t[short], rise[short], 3.0, settle_s=0.5)["rise_time_s"])
