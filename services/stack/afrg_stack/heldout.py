"""`afrg evaluate --scenario/--seed`: freshly simulated held-out trials, then the offline evaluation.

The paper's evaluation tasks ("Experiments"), F/T-controlled so the force log is the reference:
short fixed-point trials (10 s each) at different points of the edge and one long line
(90 s) per target level, at 2, 3 and 4 N. The trials are recorded exactly like the training
data (:func:`afrg_stack.collect.run_trial`, the estimator's recorder) with seeds from their
own domain (never a training seed), then both estimators of the model file run over the
recorded audio offline (:func:`afrg_estimator.evaluate.evaluate_dataset`): RMSE, MAE, bias,
RMSE per level, the paper's three plots and ``metrics.json``.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from afrg_shared.config import ConfigError, load_config, section, setting

from .collect import (SEED_DOMAIN_HELDOUT, TRAINING_UNIT_LIMIT, CollectError, CollectSettings, TrialSpec,
                      check_or_write_manifest, draw_units, edge_range_m, load_base_scenario, run_trials)


@dataclass(frozen=True)
class HeldoutSettings:
    """Settings of the held-out trials (``afrg evaluate --set heldout.x=...``)."""

    targets_n: tuple[float, ...] = setting((2.0, 3.0, 4.0), lo=0.6, hi=6.5, help="paper: 2, 3, 4 N")
    points_per_level: int = setting(3, lo=0, hi=50, help="fixed-point trials per level")
    point_s: float = setting(10.0, lo=1.0, hi=600.0, help="time in contact of a fixed-point trial (paper 10 s)")
    line_s: float = setting(90.0, lo=0.0, hi=600.0, help="duration of the line per level (paper 90 s; 0 = none)")
    point_margin_m: float = setting(0.004, lo=0.001, hi=0.05)
    control_rate_hz: float = setting(100.0, lo=10.0, hi=1000.0)
    workers: int = setting(2, lo=1, hi=64)
    units: str = setting("base", choices=("base", "randomized"),
                         help="base: the base scenario's units; randomized: every trial a fresh tool, disc "
                              "and mount (index >= 1,000,000: never a training unit), mains and profile from "
                              "the default randomized collection's ranges (dataset.supply_voltage_ratio, "
                              "dataset.factories)")


@dataclass(frozen=True)
class HeldoutConfig:
    heldout: HeldoutSettings = section(HeldoutSettings)


def heldout_and_calibrate_settings(argv: Sequence[str]):
    """``--set`` items of `afrg evaluate`: ``heldout.*`` and ``calibrate.*`` (``--calibrate-s``)."""
    from afrg_estimator.calibrate import CalibrateConfig

    argv = list(argv)
    calibrate = [a for a in argv if a.startswith("calibrate.")]
    heldout = load_config(HeldoutConfig, overrides=[a for a in argv if a not in calibrate]).heldout
    return heldout, load_config(CalibrateConfig, overrides=calibrate).calibrate


def plan_heldout(settings: HeldoutSettings, base_scenario, seed: int) -> list[TrialSpec]:
    """Fixed points spread over the edge and one line per level, seeds of the held-out domain."""
    geometry = base_scenario.geometry
    lo, hi = edge_range_m(geometry, settings.point_margin_m)
    specs: list[TrialSpec] = []
    k = 0
    for level_index, target in enumerate(settings.targets_n):
        n = settings.points_per_level
        # staggered per level so the levels do not share points
        offsets = (np.arange(n) + 0.5 + 0.25 * level_index / max(1, len(settings.targets_n))) / max(n, 1)
        jobs = [("fixed-point", float(lo + (hi - lo) * o)) for o in offsets]
        if settings.line_s > 0:
            jobs.append(("line", float(lo)))
        for job, point in jobs:
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SEED_DOMAIN_HELDOUT, k)))
            name = f"heldout_{k:03d}_{'point' if job == 'fixed-point' else 'line'}_{target:g}N"
            common = dict(name=name, job=job, mode="intermittent", target_force_n=float(target),
                          point_m=round(point, 6), scenario_seed=int(rng.integers(0, 2**31 - 1)),
                          disc_sharpness=base_scenario.disc_sharpness,
                          ambient_noise_db=base_scenario.ambient_noise_db, mic_gain_db=base_scenario.mic_gain_db)
            if settings.units == "randomized":
                common.update(draw_units(rng, CollectSettings(), unit_offset=TRAINING_UNIT_LIMIT))
            if job == "line":
                length = hi - lo
                specs.append(TrialSpec(contact_s=settings.line_s, length_m=round(length, 6),
                                       feed_rate_m_s=length / settings.line_s, **common))
            else:
                specs.append(TrialSpec(contact_s=settings.point_s, **common))
            k += 1
    return specs


def _collect_settings(settings: HeldoutSettings) -> CollectSettings:
    """The collection settings the trials run with (the controller of the training collection)."""
    return CollectSettings(control_rate_hz=settings.control_rate_hz, workers=settings.workers,
                           targets_n=tuple(settings.targets_n))


def simulate_heldout(out: str | os.PathLike, settings: HeldoutSettings = HeldoutSettings(), *,
                     scenario_path: str | os.PathLike | None = None, seed: int = 0,
                     progress: bool = True, base_scenario=None) -> Path:
    """Record the held-out trials into ``out`` (resumable); returns the dataset directory.

    The base scenario is ``base_scenario`` (a ``Scenario``) if given, else the file, else the
    default cell."""
    from afrg_estimator.dataset import DatasetRecorder
    from afrg_shared.config import to_dict

    base = base_scenario if base_scenario is not None else load_base_scenario(scenario_path)
    specs = plan_heldout(settings, base, seed)
    if not specs:
        raise CollectError("no held-out trials planned (points_per_level = 0 and line_s = 0)")
    out = Path(out)
    recorder = DatasetRecorder(out)
    from afrg_robot_sim import code_fingerprint
    manifest = {"format": "afrg-heldout", "simulator": code_fingerprint(),
                "settings": {k: v for k, v in to_dict(settings).items() if k != "workers"},
                "seed": seed, "base_scenario": to_dict(base), "trials": [s.name for s in specs]}
    check_or_write_manifest(out, manifest)
    run_trials(specs, recorder, base, _collect_settings(settings), progress=progress, desc="held-out",
               metadata={"purpose": "held-out", "heldout_seed": seed,
                         "scenario_file": str(scenario_path) if scenario_path else None})
    return out


def evaluate_simulated(model_path: str | os.PathLike, out: str | os.PathLike, *,
                       settings: HeldoutSettings = HeldoutSettings(), scenario_path: str | os.PathLike | None = None,
                       seed: int = 0, plots: bool = True, progress: bool = True, free_speed=None,
                       calibrate_s: float = 0.0, calibrate_settings=None) -> dict:
    """Simulate held-out trials into ``out/heldout_seed<N>`` and evaluate the model on them; with
    ``calibrate_s`` also the model calibrated on that much of the calibration job on the same
    cell (``calibrated_rmse_n`` and ``calibrated``, :func:`afrg_stack.calibsim.calibrated_metrics`)."""
    from afrg_estimator.evaluate import evaluate_dataset

    out = Path(out)
    t0 = time.perf_counter()
    data = simulate_heldout(out / f"heldout_seed{seed}", settings, scenario_path=scenario_path, seed=seed,
                            progress=progress)
    t1 = time.perf_counter()
    summary = evaluate_dataset(model_path, data, out, plots=plots, free_speed=free_speed)
    summary.update(heldout_seed=seed, scenario=str(scenario_path) if scenario_path else "default (aa6061 factory)",
                   simulate_wall_s=t1 - t0, evaluate_wall_s=time.perf_counter() - t1)
    if calibrate_s > 0:
        from .calibsim import calibrated_metrics

        cal = calibrated_metrics(model_path, data, out, load_base_scenario(scenario_path), seed=seed,
                                 calibrate_s=calibrate_s, settings=calibrate_settings, free_speed=free_speed,
                                 progress=progress)
        summary.update(calibrated_rmse_n=cal["rmse_n"], calibrated={k: cal[k] for k in (
            "rmse_n", "mae_n", "bias_n", "per_target", "n_pairs", "calibration", "calibration_wall_s")})
    import json

    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def main(argv: Sequence[str] | None = None, *, model_path: str, out: str, scenario: str | None, seed: int | None,
         plots: bool = True, free_speed=None, calibrate_s: float = 0.0) -> int:
    """Called by `afrg evaluate` with its parsed options; ``argv`` are ``--set heldout.x=...`` items."""
    from afrg_estimator.dataset import DatasetError
    from afrg_estimator.evaluate import format_summary
    from afrg_estimator.modelfile import ModelFileError

    try:
        settings, calibrate_settings = heldout_and_calibrate_settings(argv or ())
        summary = evaluate_simulated(model_path, out, settings=settings, scenario_path=scenario,
                                     seed=0 if seed is None else seed, plots=plots, free_speed=free_speed,
                                     calibrate_s=calibrate_s, calibrate_settings=calibrate_settings)
    except (ConfigError, CollectError, DatasetError, ModelFileError, OSError, ValueError) as exc:
        print(f"afrg evaluate: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    if "calibrated" in summary:
        c = summary["calibrated"]
        print(f"calibrated on {calibrate_s:g} s of the calibration job ({c['calibration']['method']}): RMSE "
              f"{summary['rmse_n']:.3f} -> {c['rmse_n']:.3f} N, bias {summary['bias_n']:+.3f} -> {c['bias_n']:+.3f} N "
              f"(calibration {c['calibration_wall_s']:.1f} s)")
    print(f"held-out trials simulated in {summary['simulate_wall_s']:.1f} s, evaluated in "
          f"{summary['evaluate_wall_s']:.1f} s; wrote {out}/metrics.json")
    return 0


__all__ = ["HeldoutSettings", "plan_heldout", "simulate_heldout", "evaluate_simulated", "main"]
