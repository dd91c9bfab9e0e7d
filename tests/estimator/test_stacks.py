"""Stacks are consecutive frames of one trial labelled with the force at their last frame."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_estimator.stacks import build_stacks, label_frames


def _trial(n, n_bins=35, t0=0.0, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    times = t0 + np.arange(n) / rate
    return {"frames": rng.random((n, n_bins)).astype(np.float32), "frame_times_s": times,
            "force_times_s": times.copy(), "force_n": rng.uniform(0, 7, n)}


def test_stack_columns_are_consecutive_frames_oldest_first_and_label_is_last_frame_force():
    trial = _trial(100)
    s = build_stacks([trial], stack_len=40)
    assert len(s) == 61
    X = s.gather(np.array([0, 25]))
    assert X.shape == (2, 35, 40)
    np.testing.assert_array_equal(X[0], trial["frames"][0:40].T)
    np.testing.assert_array_equal(X[1], trial["frames"][25:65].T)
    assert s.labels_n[25] == pytest.approx(trial["force_n"][64])


def test_stacks_never_straddle_two_trials():
    a, b = _trial(50, seed=1), _trial(70, t0=100.0, seed=2)
    s = build_stacks([a, b], stack_len=40)
    assert len(s) == (50 - 39) + (70 - 39)
    X = s.X
    frames = np.concatenate([a["frames"], b["frames"]])
    for i in range(len(s)):
        first_row = s.end_index[i] - 39
        start, stop = s.trial_frame_range(int(s.trial_of_stack[i]))
        assert start <= first_row and s.end_index[i] < stop
        np.testing.assert_array_equal(X[i], frames[first_row : s.end_index[i] + 1].T)


def test_frames_with_audio_gaps_are_in_no_stack():
    trial = _trial(100)
    trial["frame_gap"] = np.zeros(100, bool)
    trial["frame_gap"][50] = True
    s = build_stacks([trial], stack_len=40)
    assert np.all((s.end_index < 50) | (s.end_index - 39 > 50))
    assert len(s) == (50 - 39) + (100 - 51 - 39)


def test_labels_interpolate_a_force_log_at_another_rate_and_drop_frames_outside_it():
    ft = np.arange(0, 2.0, 0.002)  # 500 Hz F/T log
    fn = 2.0 + ft  # a ramp
    frame_t = np.array([-0.5, 0.1005, 1.0, 3.0])
    label, ok = label_frames(frame_t, ft, fn, max_gap_s=0.01)
    assert list(ok) == [False, True, True, False]
    assert label[1] == pytest.approx(2.1005) and label[2] == pytest.approx(3.0)


def test_mismatched_bins_or_bad_values_are_rejected():
    with pytest.raises(ValueError, match="bins"):
        build_stacks([_trial(50), _trial(50, n_bins=30)])
    bad = _trial(50)
    bad["frames"][3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        build_stacks([bad])


def test_fingerprint_changes_with_the_data():
    a = build_stacks([_trial(60, seed=1)])
    b = build_stacks([_trial(60, seed=1)])
    c = build_stacks([_trial(60, seed=2)])
    assert a.fingerprint() == b.fingerprint() != c.fingerprint()
