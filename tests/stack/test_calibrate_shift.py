"""Sixty seconds of calibration on a shifted cell: the shipped model, simulated, in process.

The deterministic cell with its mains 5 % low (the shipped model's worst supply level, docs/estimator.md)
and the nominal cell, each: held-out trials (F/T-controlled, seeds of the held-out domain), the
calibration job's 60 s in contact (seeds of the calibration domain), `afrg calibrate`'s default
(isotonic) and the evaluation before and after: `afrg evaluate --calibrate-s 60` on a shorter
held-out set. The simulator is not told what the estimator reads; both recordings are audio and
F/T force only. The README's calibration table quotes this test's figures. About 12 minutes on
this 2-core machine under load 10-40 (the simulation of 2 x 60 s of calibration and 2 x 75 s of
held-out trials dominates).
"""

from __future__ import annotations

import json

import pytest

from afrg_estimator.evaluate import evaluate_dataset
from afrg_estimator.modelfile import default_model_path
from afrg_stack.calibsim import calibrated_metrics
from afrg_stack.collect import load_base_scenario
from afrg_stack.heldout import HeldoutSettings, evaluate_simulated, simulate_heldout
from afrg_stack.shifts import SUITES, level_scenario

pytestmark = pytest.mark.timeout(900)

SEED = 5001
HELDOUT = HeldoutSettings(points_per_level=1, line_s=15.0)


def _before_after(tmp_path, name: str, fields: dict) -> tuple[dict, dict]:
    model = default_model_path()
    assert model is not None, "the shipped model is not installed"
    scenario = level_scenario(load_base_scenario(None), fields)
    slug = name.replace(" ", "_").replace("%", "pct").replace("-", "m")
    held = simulate_heldout(tmp_path / f"heldout_{slug}", HELDOUT, base_scenario=scenario, seed=SEED, progress=False)
    before = evaluate_dataset(model, held, tmp_path / f"eval_{slug}", plots=False)
    after = calibrated_metrics(model, held, tmp_path / f"calibrated_{slug}", scenario, seed=SEED, calibrate_s=60.0,
                               progress=False)
    print(f"{name}: RMSE {before['rmse_n']:.3f} -> {after['rmse_n']:.3f} N, bias {before['bias_n']:+.3f} -> "
          f"{after['bias_n']:+.3f} N, {after['n_pairs']} pairs, calibration {after['calibration_wall_s']:.1f} s, "
          f"{after['calibration']['contact_s']:.1f} s in contact")
    return before, after


def test_sixty_seconds_of_calibration_undo_a_low_mains_and_leave_the_nominal_cell_alone(tmp_path):
    low = dict(SUITES["supply"])["mains -5 %"]
    low_before, low_after = _before_after(tmp_path, "mains -5 %", low)
    # the nominal cell through `afrg evaluate --calibrate-s 60`'s code: metrics.json has both figures
    summary = evaluate_simulated(default_model_path(), tmp_path / "nominal", settings=HELDOUT, seed=SEED, plots=False,
                                 progress=False, calibrate_s=60.0)
    on_disk = json.loads((tmp_path / "nominal" / "metrics.json").read_text())
    assert on_disk["calibrated_rmse_n"] == pytest.approx(summary["calibrated"]["rmse_n"])
    nominal_before, nominal_after = summary, summary["calibrated"]
    print(f"nominal: RMSE {nominal_before['rmse_n']:.3f} -> {nominal_after['rmse_n']:.3f} N, bias "
          f"{nominal_before['bias_n']:+.3f} -> {nominal_after['bias_n']:+.3f} N, {nominal_after['n_pairs']} pairs")
    assert low_after["calibration"]["contact_s"] <= 60.5 and low_after["calibration"]["method"] == "isotonic"
    # measured 2026-12-17 (README, "Calibration of a new cell"): mains -5 % 0.903 -> 0.238 N (bias +0.862 ->
    # +0.077 N), nominal 0.223 -> 0.219 N (-1.8 %); the targets are the bounds, each with its margin
    assert low_after["rmse_n"] <= 0.5 * low_before["rmse_n"]  # >= 2x better on a severe level (measured 3.8x)
    assert low_after["rmse_n"] <= 1.3 * nominal_before["rmse_n"]  # <= 1.3x in distribution (measured 1.07x)
    assert abs(low_after["bias_n"]) < 0.15  # measured +0.077 N
    # in distribution the calibration changes the RMSE by <= 5 % (measured -1.8 %)
    assert abs(nominal_after["rmse_n"] / nominal_before["rmse_n"] - 1.0) <= 0.05
