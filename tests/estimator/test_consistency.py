"""The consistency check of the estimate confidence: PSDRegNet against the tool's speed drop.

A disagreement that lasts makes estimates invalid with its reason, a short one does not; the
offline rating equals the streaming one; the statistic `afrg train` / `afrg model add-stats`
fits round-trips through the model file, which keeps everything else; nominal frames stay
valid where a shift that moves the dominant peak off the tool's line makes them invalid."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from afrg_estimator.confidence import ConfidenceTracker, rate_estimates, rule_from_bundle
from afrg_estimator.consistency import Consistency, window_mean
from afrg_estimator.core import PsdRegNetEstimator
from afrg_estimator.evaluate import collect_pairs, summarise
from afrg_estimator.modelfile import load_model
from afrg_estimator.stacks import build_stacks
from afrg_estimator.stats import add_consistency_from_stacks, consistency_of, write_consistency
from afrg_estimator.synthetic import synth_trials
from afrg_shared.spectrum import peak_frequencies

CURVE_HZ, CURVE_N = np.array([300.0, 550.0]), np.array([7.0, 0.0])  # the random model's baseline curve


def peak_at(force_n: float) -> float:
    """The frequency the curve maps to ``force_n``."""
    return float(np.interp(-force_n, -CURVE_N, CURVE_HZ))


def tracker(threshold_n: float = 0.3, smooth_frames: int = 50) -> ConfidenceTracker:
    from afrg_estimator.confidence import ConfidenceRule

    check = Consistency(CURVE_HZ, CURVE_N, threshold_n, smooth_frames)
    return ConfidenceTracker(ConfidenceRule(250.0, 10.0, (250.0, 590.0), consistency=check))


def rated(t: ConfidenceTracker, force_n: float, peak_force_n: float) -> tuple[float, str]:
    """Rate an estimate ``force_n`` of a frame whose peak says ``peak_force_n``."""
    frame = np.zeros(35, np.float32)
    k = (peak_at(peak_force_n) - 250.0) / 10.0
    frame[:] = np.exp(-0.5 * ((np.arange(35) - k) / 0.8) ** 2)
    conf, reason = t.step(frame)
    return t.rate_estimate(force_n, conf, reason)


def test_a_lasting_disagreement_makes_estimates_invalid_and_says_so_a_short_one_does_not():
    t = tracker()
    agree = [rated(t, 3.0 + 0.1 * np.sin(i), 3.0) for i in range(60)]
    assert min(c for c, _ in agree) == 1.0
    spike = [rated(t, 5.0, 3.0) for _ in range(5)]  # 5 frames 2 N apart: a transient
    assert min(c for c, _ in spike) > 0.5
    for _ in range(60):
        rated(t, 3.0, 3.0)
    lasting = [rated(t, 5.0, 3.0) for _ in range(60)]  # the same 2 N, for 0.6 s
    conf, reason = lasting[-1]
    assert conf < 0.5 and reason.startswith("estimate disagrees with the tool's speed drop")
    t.reset()  # a gap restarts the average
    assert rated(t, 3.0, 3.0)[0] == 1.0


def test_offline_rating_with_the_consistency_check_equals_streaming(random_model_file):
    bundle = load_model(random_model_file)
    trial = synth_trials(1, 200, seed=3, targets_n=(3.0,), peak_bin_at_zero=26.0, noise=0.02)[0]
    frames = trial["frames"]
    gap = np.zeros(len(frames), bool)
    gap[100] = True
    check = consistency_of(bundle, [(frames, gap)])
    force, has = PsdRegNetEstimator(bundle, warmup_runs=0, min_confidence=0.0).run_offline(frames, gap)
    avg = check.averaged(force, peak_frequencies(frames, 250.0, 10.0), has)
    rule = dataclasses.replace(rule_from_bundle(bundle, hold_frames=40), consistency=dataclasses.replace(
        check, threshold_n=float(np.exp(np.nanmedian(avg)))))  # so that the check decides some frames
    streaming = PsdRegNetEstimator(bundle, warmup_runs=0, confidence=rule)
    outs = [streaming.step(f, gap=bool(g), tick=i) for i, (f, g) in enumerate(zip(frames, gap))]
    _, valid, conf = PsdRegNetEstimator(bundle, warmup_runs=0, confidence=rule).run_offline(
        frames, gap, batch=64, with_confidence=True)
    np.testing.assert_allclose(conf, [o.confidence for o in outs], atol=1e-6)
    assert valid.tolist() == [o.valid for o in outs]
    assert 0 < np.mean(conf[has] < 1.0) < 1  # the check took part


def test_window_mean_restarts_at_a_restart():
    v = np.array([1.0, 3.0, 5.0, 7.0, 100.0, 2.0])
    restart = np.array([True, False, False, False, True, False])
    np.testing.assert_allclose(window_mean(v, restart, 2), [1.0, 2.0, 4.0, 6.0, 100.0, 51.0])


def test_the_fitted_statistic_round_trips_through_the_model_file_and_keeps_the_rest(random_model_file, tmp_path):
    before = load_model(random_model_file)
    assert rule_from_bundle(before).consistency is None
    stacks = build_stacks(synth_trials(4, 150, seed=1, peak_bin_at_zero=26.0))
    path = add_consistency_from_stacks(random_model_file, stacks)
    after = load_model(path)
    check = rule_from_bundle(after).consistency
    assert check is not None and check.threshold_n > 0 and check.n_frames == 4 * (150 - 39)
    assert check.to_dict() == Consistency.from_dict(after.metadata["confidence"]["consistency"]).to_dict()
    np.testing.assert_array_equal(check.curve_freq_hz, before.baseline["curve_freq_hz"])
    assert after.metadata["note"] == "random init" and after.baseline == before.baseline
    for k, v in before.net.state_dict().items():
        assert torch.equal(v, after.net.state_dict()[k])
    assert after.metadata["confidence_stats"]["source"] == "afrg train"
    refit = consistency_of(after, [(t["frames"], None) for t in synth_trials(4, 150, seed=1, peak_bin_at_zero=26.0)])
    assert refit.threshold_n == pytest.approx(check.threshold_n)  # the same frames, the same statistic
    out = write_consistency(path, dataclasses.replace(check, threshold_n=1.5), {"source": "test"}, tmp_path / "o.pt")
    assert rule_from_bundle(load_model(out)).consistency.threshold_n == 1.5
    assert rule_from_bundle(load_model(path)).consistency.threshold_n == pytest.approx(check.threshold_n)


def test_nominal_frames_stay_valid_where_a_line_that_outshines_the_tool_makes_them_invalid(random_model_file):
    train = synth_trials(10, 300, seed=1, targets_n=(2.0, 3.0, 4.0), peak_bin_at_zero=26.0)
    bundle = load_model(add_consistency_from_stacks(random_model_file, build_stacks(train)))

    def estimators():
        from afrg_estimator.core import make_estimator

        return {"psdregnet": make_estimator("psdregnet", bundle, min_confidence=0.0)}

    nominal = synth_trials(6, 300, seed=11, targets_n=(2.0, 3.0, 4.0), peak_bin_at_zero=26.0)
    shifted = [dict(t) for t in nominal]
    for t in shifted:  # a factory line at 320 Hz, stronger than the tool: the peak says ~6.4 N whatever the load
        frames = np.array(t["frames"])
        frames[:, 7] = 1.5
        t["frames"] = (frames / frames.max(axis=1, keepdims=True)).astype(np.float32)
    a = summarise(collect_pairs(estimators(), nominal))
    b = summarise(collect_pairs(estimators(), shifted))
    assert a["fraction_below_min_confidence"] <= 0.01  # nominal false-invalid rate
    assert b["fraction_below_min_confidence"] > 0.3 and b["mean_confidence"] < a["mean_confidence"] - 0.2
    rows = np.flatnonzero(np.isfinite(np.array(nominal[0]["frames"][:, 0])))
    assert rate_estimates(rule_from_bundle(bundle), nominal[0]["frames"][rows], np.zeros(rows.size),
                          np.zeros(rows.size, bool), np.ones(rows.size)).tolist() == [1.0] * rows.size  # no estimate


def test_a_calibrated_model_does_not_use_the_check_its_calibration_has_not_refitted(random_model_file, tmp_path):
    stacks = build_stacks(synth_trials(2, 150, seed=1, peak_bin_at_zero=26.0))
    bundle = load_model(add_consistency_from_stacks(random_model_file, stacks))
    assert rule_from_bundle(bundle).consistency is not None
    bundle.metadata["calibration"] = {"method": "isotonic"}  # its force is mapped, the baseline curve is not
    assert rule_from_bundle(bundle).consistency is None
