"""The disc-life tracker's core (afrg_audio.disc_life), no Zenoh: work from the speed drop, the
wear rate's update from the spectral indicator, the replace flag, reset, the model file."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from afrg_audio.disc_life import (DiscLifeSettings, DiscLifeTracker, MaterialWear, WearModel, default_model_path,
                                  load_power_w)
from afrg_shared.config import ConfigError

FS = 96_000
HOP = 960
F0 = 577.6

WEAR = MaterialWear(torque_k_nm=0.07, wear_work_j=4000.0, wear_work_rel_sigma=0.3, mu_new=0.55, mu_worn=0.3,
                    band_lo_hz=4000.0, band_hi_hz=8000.0, sub_block_s=0.003)


def noise(n: int, seed: int = 0) -> np.ndarray:
    return (0.05 * np.random.default_rng(seed).standard_normal(n)).astype(np.float32)


def run(tracker: DiscLifeTracker, ticks: int, peak_hz: float, t0: int = 0) -> list:
    x = noise(HOP)
    out = []
    for i in range(t0, t0 + ticks):
        est = tracker.step(i, i / 100.0, peak_hz, x, F0)
        if est is not None:
            out.append(est)
    return out


def test_the_friction_work_is_the_load_torque_from_the_speed_drop_times_the_speed():
    drop, p = load_power_w(WEAR, 0.8 * F0, F0, 0.01)
    assert drop == pytest.approx(0.2)
    assert p == pytest.approx(0.07 * 0.2 * 2 * math.pi * 0.8 * F0)
    assert load_power_w(WEAR, 0.995 * F0, F0, 0.01)[1] == 0.0  # within the contact dead band: in the air
    tracker = DiscLifeTracker(DiscLifeSettings(), WEAR, FS)
    run(tracker, 300, 0.8 * F0)
    assert tracker.work_j == pytest.approx(p * 3.0, rel=1e-9)
    run(tracker, 100, F0, t0=300)  # free running adds nothing
    assert tracker.work_j == pytest.approx(p * 3.0, rel=1e-9)
    s = math.exp(-tracker.work_j / 4000.0)
    est = tracker.last
    assert est.sharpness == pytest.approx(s) and est.mu_predicted == pytest.approx(0.3 + 0.25 * s)
    assert est.life_used == pytest.approx(math.log(s) / math.log(0.3))


def test_the_replace_flag_rises_once_at_the_threshold_is_published_at_once_and_reset_clears_it():
    st = DiscLifeSettings(replace_at_life=0.7, publish_period_s=1.0)
    tracker = DiscLifeTracker(st, WEAR, FS)
    # life 0.7 at ln s = 0.7 ln 0.3: W = 0.843 * 4000 J; at a 30 % drop ~ 53 W -> ~63 s
    published = run(tracker, 8000, 0.7 * F0)
    flagged = [e for e in published if e.replace]
    assert flagged, "the flag never rose"
    first = flagged[0]
    assert first.life_used == pytest.approx(0.7, abs=0.002)  # the period it crossed, not the next publish
    assert all(e.replace for e in published[published.index(first):])
    assert all(not e.replace for e in published[:published.index(first)])
    tracker.reset()
    est = tracker.estimate(0, 0.0)
    assert not est.replace and est.friction_work_j == 0.0 and est.sharpness == 1.0


def test_indicator_windows_pull_the_wear_rate_towards_what_the_spectrum_says():
    """An indicator that reads ln s = L = -W1 / 2600 J (a disc wearing 1.5x faster than the
    material's 4000 J), counted only from min_work_j = 0.9 W1 on (so every window it updates on
    was taken near W1): the tracker's ln s at W1 moves from the prior's -W1 / 4000 J to L."""
    k_drop_power = load_power_w(WEAR, 0.8 * F0, F0, 0.01)[1]
    ticks = 4000  # 40 s at ~40.6 W: W1 ~ 1624 J
    w1 = k_drop_power * ticks / 100.0
    ln_s = -w1 / 2600.0
    st = DiscLifeSettings(window_s=0.5, min_work_j=0.9 * w1, min_indicator_r2=0.5)
    wear = dataclasses.replace(WEAR, indicator_coef=(ln_s, 0.0, 0.0, 0.0), indicator_sigma=0.15, indicator_r2=0.8)
    tracker = DiscLifeTracker(st, wear, FS)
    run(tracker, 3000, 0.8 * F0)  # W = 0.75 W1: below min_work_j, windows do not count
    assert tracker.windows == 0 and tracker.theta == pytest.approx(1 / 4000.0)
    run(tracker, ticks - 3000, 0.8 * F0, t0=3000)
    assert tracker.windows >= 5
    prior_error = abs(-w1 / 4000.0 - ln_s)
    assert abs(tracker.ln_sharpness - ln_s) < 0.35 * prior_error
    # an indicator the fit did not trust is not used
    weak = DiscLifeTracker(st, dataclasses.replace(wear, indicator_r2=0.2), FS)
    run(weak, ticks, 0.8 * F0)
    assert weak.windows == 0 and weak.ln_sharpness == pytest.approx(-weak.work_j / 4000.0)


def test_the_wear_model_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    model = WearModel({"sus304": dataclasses.replace(WEAR, indicator_coef=(1.0, -2.0, 0.0, 0.5))})
    model.save(tmp_path / "m.json")
    back = WearModel.load(tmp_path / "m.json")
    assert back.material("sus304") == model.material("sus304")
    with pytest.raises(ConfigError, match="only"):
        back.material("aa6061")
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(ConfigError, match="not an afrg-disc-wear-model"):
        WearModel.load(tmp_path / "bad.json")


def test_the_shipped_models_cover_both_materials():
    shipped = WearModel.load(default_model_path())
    for material in ("sus304", "aa6061"):
        w = shipped.material(material)
        # (the aluminium collection's discs stay sharp: its mu is a constant, MIN_SHARPNESS_SPAN)
        assert w.torque_k_nm > 0 and w.wear_work_j > 0 and w.mu_new >= w.mu_worn > 0
    # stainless wears a hundred times faster than aluminium (the simulator's materials)
    assert shipped.material("aa6061").wear_work_j > 50 * shipped.material("sus304").wear_work_j
    det = WearModel.load(default_model_path().parent / "disc_wear_deterministic.json").material("sus304")
    assert det.indicator_r2 < 0.5  # the deterministic cell's sound does not change with wear
