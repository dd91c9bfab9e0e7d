"""`afrg calibrate` core: refusals that name what is missing, the inverse fits, the model file it writes."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_estimator.calibrate import (CalibrateSettings, CalibrationRefused, apply_output_map, calibrate_bundle,
                                      check_recording, fit_affine, fit_isotonic)
from afrg_estimator.core import PsdRegNetEstimator
from afrg_estimator.modelfile import ModelFileError, load_model, save_model
from afrg_estimator.stacks import build_stacks
from afrg_estimator.synthetic import synth_trials


def _ramp_labels(seconds: float, lo: float = 0.0, hi: float = 7.2, rate_hz: float = 100.0) -> np.ndarray:
    return np.linspace(lo, hi, int(seconds * rate_hz))


def test_a_recording_too_short_is_refused_naming_the_time_in_contact():
    with pytest.raises(CalibrationRefused, match=r"too short: 20\.0 s labelled in contact.*at least .* 30 s"):
        check_recording(_ramp_labels(20.0, lo=0.6), 100.0, CalibrateSettings())


def test_a_recording_not_covering_the_range_is_refused_naming_the_missing_end():
    with pytest.raises(CalibrationRefused, match=r"does not cover 1-7 N.*nothing above 3\.\d\d N \(needs up to 7 N\)"):
        check_recording(_ramp_labels(60.0, lo=2.0, hi=4.0), 100.0, CalibrateSettings())
    with pytest.raises(CalibrationRefused, match=r"nothing below 3\.\d\d N \(needs down to 1 N\)"):
        check_recording(_ramp_labels(60.0, lo=3.0, hi=7.0), 100.0, CalibrateSettings())
    coverage = check_recording(_ramp_labels(60.0), 100.0, CalibrateSettings())
    assert coverage["contact_s"] == pytest.approx(60.0 * (7.2 - 0.5) / 7.2, abs=0.05)


def test_the_inverse_fits_do_not_pull_production_forces_to_the_recordings_mean():
    """Calibrate on 0-7 N, apply at 2-4 N: a forward fit (force on a noisy estimate) reads the
    production forces towards the recording's mean; the inverse fits do not."""
    rng = np.random.default_rng(3)
    for true, fit, noise in ((lambda f: 0.7 * f + 0.4, "affine", 1.0),
                             (lambda f: 0.6 * f + 0.08 * f ** 2 - 0.3, "isotonic", 0.5)):
        f_cal = rng.uniform(0.0, 7.0, 6000)
        e_cal = true(f_cal) + rng.normal(0.0, noise, f_cal.size)
        f_use = rng.uniform(2.0, 4.0, 6000)
        e_use = true(f_use) + rng.normal(0.0, noise, f_use.size)
        if fit == "affine":
            a, b = fit_affine(e_cal, f_cal)
            mapped = a * e_use + b
        else:
            mapped = apply_output_map(e_use, fit_isotonic(e_cal, f_cal, 40))
        forward_a, forward_b = np.polyfit(e_cal, f_cal, 1)
        assert abs(np.mean(mapped - f_use)) < 0.05, fit
        assert abs(np.mean(forward_a * e_use + forward_b - f_use)) > 0.1, fit


def test_an_output_map_that_decreases_is_refused_by_the_model_file(tmp_path, random_model_file):
    bundle = load_model(random_model_file)
    with pytest.raises(ModelFileError, match="x_n must increase"):
        save_model(tmp_path / "bad.pt", bundle.net, label_mean_n=1.0, label_std_n=1.0,
                   encoder_settings=bundle.encoder_settings, output_map={"x_n": [2.0, 1.0], "y_n": [0.0, 1.0]})


def test_a_head_calibration_fits_the_recording_and_its_file_names_base_data_and_method(tmp_path, random_model_file):
    trials = synth_trials(4, 300, seed=4, targets_n=(7.0, 1.5))
    stacks = build_stacks(trials)
    base = load_model(random_model_file)
    settings = CalibrateSettings(method="head_isotonic", min_contact_s=5.0, epochs=8, learning_rate=3e-3)
    result = calibrate_bundle(base, stacks, 100.0, settings, progress=False)
    record = result.record
    assert record["fit_rmse_after_n"] < 0.5 * record["fit_rmse_before_n"]
    assert record["data_fingerprint"] == stacks.fingerprint() and record["method"] == "head_isotonic"
    path = save_model(tmp_path / "cal.pt", result.net, label_mean_n=result.label_mean_n,
                      label_std_n=result.label_std_n, encoder_settings=base.encoder_settings,
                      metadata={"calibration": record}, output_map=result.output_map)
    loaded = load_model(path)
    assert loaded.output_map == result.output_map and loaded.short_hash != base.short_hash
    # the streaming core applies the file's output map to the network's force
    est = PsdRegNetEstimator(loaded, warmup_runs=0, min_confidence=0.0)
    raw = PsdRegNetEstimator(load_model(path), warmup_runs=0, min_confidence=0.0)
    raw._map = None
    frames = trials[0]["frames"][:45]
    mapped = [est.step(f) for f in frames][-1].force_n
    unmapped = [raw.step(f) for f in frames][-1].force_n
    assert mapped == pytest.approx(float(np.interp(unmapped, result.output_map["x_n"], result.output_map["y_n"])))
    # the convolutions did not move: only the head was tuned
    for name, tensor in loaded.net.state_dict().items():
        if name.startswith(("features", "mask")):
            assert np.array_equal(tensor.numpy(), base.net.state_dict()[name].numpy()), name
