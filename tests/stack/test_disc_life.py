"""Disc life on the realistic cell (issue 17 item 4): the shipped wear model on held-out SUS304
disc units (>= 1000, never training units) and on an aluminium collection, and the fit itself.

The tracker reads the audio and the PSD frames only; the simulator's truth scores it here.
Full-length figures (ten units, the 1400 s aluminium collection): docs/audio.md, "Disc life".
"""

from __future__ import annotations

import dataclasses

import pytest

from afrg_audio.disc_life import DiscLifeSettings, WearModel, default_model_path
from afrg_stack.collect import CollectSettings, collect
from afrg_stack.disc import aluminium_check, evaluate_unit, fit
from afrg_stack.experiments import scenario_path

SETTINGS = DiscLifeSettings(enabled=True)  # the defaults: replace at life 0.7, end of life at sharpness 0.3


@pytest.mark.parametrize("disc_unit", [1000, 1001, 1002])
def test_the_replace_alert_fires_before_a_held_out_sus304_disc_is_worn_to_sharpness_0_3(disc_unit):
    """README: the alert fires before sharpness 0.3 (measured 0.48-0.49 on these three units);
    held with a margin of 0.1 of sharpness (at >= 0.4), and not on a fresh disc (< 0.9)."""
    wear = WearModel.load(default_model_path()).material("sus304")
    r = evaluate_unit(disc_unit, SETTINGS, wear, scenario=scenario_path("sus304_realistic.toml"), stop_at_alert=True)
    assert r["alert"] is not None, r["final_true_sharpness"]
    assert 0.4 <= r["alert"]["true_sharpness"] < 0.9
    assert r["spectral_windows"] > 0  # the indicator took part


def test_an_aluminium_collection_does_not_wear_the_disc_out(tmp_path):
    """README: no flag on aluminium (docs/audio.md: life used 0.120 over the 1400 s collection;
    0.017 measured here). Here a 200 s collection of the realistic AA6061 cell in a row on one tracker: life used grows
    linearly with the friction work (the aluminium indicator is off), so 1400 s stays below the
    0.7 threshold if 200 s stays below 0.1; held at 0.05."""
    out = tmp_path / "al"
    collect(out, CollectSettings(total_s=200.0, workers=1), scenario_path=scenario_path("aa6061_realistic.toml"),
            progress=False)
    wear = WearModel.load(default_model_path()).material("aa6061")
    r = aluminium_check(out, dataclasses.replace(SETTINGS, material="aa6061"), wear)
    assert r["contact_s"] > 150 and not r["flagged"]
    assert 0 < r["life_used"] < 0.05


def test_the_fit_recovers_the_deterministic_cells_wear_constants(tmp_path):
    """On the deterministic SUS304 cell (one disc model, W_wear = 4000 J, mu 0.55 -> 0.30): six
    short F/T-controlled trials on used discs give the constants within a few per cent; the
    cell's sound does not change with wear, so the indicator explains little and stays off."""
    out = tmp_path / "sus"
    collect(out, CollectSettings(total_s=60.0, trial_s=10.0, workers=1, disc_sharpness=(0.2, 1.0),
                                 targets_n=(3.0, 4.0)),
            scenario_path=scenario_path("sus304_new_disc.toml"), progress=False)
    w = fit([out]).material("sus304")
    assert w.wear_work_j == pytest.approx(4000.0, rel=0.05)
    assert w.mu_new == pytest.approx(0.55, abs=0.01) and w.mu_worn == pytest.approx(0.30, abs=0.02)
    assert w.indicator_r2 < DiscLifeSettings().min_indicator_r2
