"""The peak-tracking baseline: sub-bin peak, jump gate, monotone curve, streaming interface."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_estimator.baseline import (FrequencyForceCurve, PeakTracker, PeakTrackerParams, PeakTrackingEstimator,
                                     fit_baseline, isotonic_fit, peak_frequency)
from afrg_estimator.stacks import build_stacks
from afrg_estimator.synthetic import synth_trials

PARAMS = PeakTrackerParams(f_start_hz=250.0, df_hz=10.0, gate_hz=40.0, reacquire_frames=5, median_frames=1)


def _gauss_frame(centre_bin, width=1.2, n=35):
    return np.exp(-0.5 * ((np.arange(n) - centre_bin) / width) ** 2).astype(np.float32)


@pytest.mark.parametrize("centre", [10.0, 10.3, 17.5, 22.8])
def test_subbin_interpolation_finds_the_peak_between_bins(centre):
    f = peak_frequency(_gauss_frame(centre), 250.0, 10.0)
    assert f == pytest.approx(250.0 + 10.0 * centre, abs=0.05)
    coarse = peak_frequency(_gauss_frame(centre), 250.0, 10.0, subbin=False)
    assert abs(f - (250 + 10 * centre)) <= abs(coarse - (250 + 10 * centre)) + 1e-9


def test_jump_gate_holds_through_a_one_frame_outlier_and_reacquires_a_lasting_jump():
    tracker = PeakTracker(PARAMS)
    for _ in range(5):
        base = tracker.step(_gauss_frame(20.0))
    assert tracker.step(_gauss_frame(5.0)) == base  # 150 Hz jump for one frame: rejected
    assert tracker.step(_gauss_frame(20.0)) == base
    outs = [tracker.step(_gauss_frame(5.0)) for _ in range(PARAMS.reacquire_frames)]
    assert outs[:-1] == [base] * (PARAMS.reacquire_frames - 1)
    assert outs[-1] == pytest.approx(300.0, abs=0.5)  # the tool really changed speed


def test_isotonic_fit_is_monotone_and_reproduces_monotone_data():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 10, 300)
    y = -0.7 * x + rng.normal(0, 1.0, 300)
    kx, ky = isotonic_fit(x, y, increasing=False)
    assert np.all(np.diff(kx) > 0) and np.all(np.diff(ky) <= 1e-12)
    xm = np.arange(10.0)
    kx2, ky2 = isotonic_fit(xm, 3 - xm, increasing=False)
    np.testing.assert_allclose(ky2, 3 - xm)


def test_curve_direction_comes_from_the_data():
    f = np.linspace(300, 500, 50)
    down = FrequencyForceCurve.fit(f, 10 - 0.02 * f, bin_hz=1.0)
    up = FrequencyForceCurve.fit(f, 0.02 * f, bin_hz=1.0)
    assert down(320.0) > down(480.0) and up(320.0) < up(480.0)


def test_fitted_baseline_tracks_force_on_held_out_synthetic_trials():
    train = build_stacks(synth_trials(6, 300, seed=0))
    est = fit_baseline(train, PeakTrackerParams(250.0, 10.0))
    held = build_stacks(synth_trials(4, 300, seed=7))
    errors = []
    for t in range(4):
        start, stop = held.trial_frame_range(t)
        est.reset()
        out = np.array([est.step(f).force_n for f in held.frames[start:stop]])
        mine = held.trial_of_stack == t
        errors.append(out[held.end_index[mine] - start] - held.labels_n[mine])
    rmse = np.sqrt(np.mean(np.concatenate(errors) ** 2))
    assert rmse < 0.5 * held.labels_n.std()


def test_streaming_validity_gaps_and_persistence():
    est = PeakTrackingEstimator(PARAMS, FrequencyForceCurve(np.array([300.0, 500.0]), np.array([7.0, 0.0])))
    assert est.step(_gauss_frame(15.0), tick=1).valid
    assert not est.step(_gauss_frame(15.0), gap=True, tick=2).valid
    again = est.step(_gauss_frame(15.0), tick=3)
    assert again.valid and again.force_n == pytest.approx(7.0 * (500 - 400) / 200, abs=0.05)
    clone = PeakTrackingEstimator.from_dict(est.to_dict())
    assert clone.step(_gauss_frame(12.0)).force_n == pytest.approx(est.step(_gauss_frame(12.0)).force_n)
    with pytest.raises(ValueError, match="baseline"):
        PeakTrackingEstimator.from_dict({"params": {"f_start_hz": 1.0}})
