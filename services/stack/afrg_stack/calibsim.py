"""The calibration job on a simulated cell, in process: what `afrg evaluate --calibrate-s` records.

The passes are the controller's own plan of a ``calibrate`` job
(:func:`afrg_controller.jobs.plan_job`: ramped and stepped passes from 1 N up to the top force,
``contact_s`` in contact in all); each pass is recorded as one trial, as `afrg dataset record`
cuts a live calibration job, under F/T control (:func:`afrg_stack.collect.run_trials`). Seeds come
from their own domain (``SEED_DOMAIN_CALIBRATION``), so no calibration trial shares a seed with a
training or held-out trial. The simulator is never told what the estimator reads: the recording
holds the audio and the F/T force, as on a real cell.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .collect import SEED_DOMAIN_CALIBRATION, CollectError, CollectSettings, TrialSpec, check_or_write_manifest

#: the hard limit the calibration runs under (a 7 N top force needs one above 7 N + trip margin)
CALIBRATION_FORCE_LIMIT_N = 9.0


def plan_calibration(base_scenario, seed: int, contact_s: float = 60.0, high_n: float = 0.0) -> list[TrialSpec]:
    """One trial per pass of the controller's ``calibrate`` plan (``high_n`` 0: its default top)."""
    from afrg_controller.config import ControllerSettings
    from afrg_controller.jobs import plan_job
    from afrg_shared.messages import JobRequest

    request = JobRequest(seq=0, t=0.0, action="start", job_id="calibrate", job="calibrate", target_force_n=high_n,
                         duration_s=contact_s)
    settings = ControllerSettings(force_limit_n=CALIBRATION_FORCE_LIMIT_N, geometry=base_scenario.geometry)
    plan = plan_job(request, settings, "calibrate")
    specs = []
    for k, p in enumerate(plan.passes):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SEED_DOMAIN_CALIBRATION, k)))
        ramp_s = plan.ramp_of(p)
        specs.append(TrialSpec(name=f"calibrate_{k:02d}_{plan.target_of(p):.2f}N", job="fixed-point",
                               mode="continuous" if ramp_s > 0 else "intermittent", target_force_n=plan.target_of(p),
                               contact_s=p.contact_s, point_m=p.start_m, ramp_s=ramp_s,
                               scenario_seed=int(rng.integers(0, 2**31 - 1)),
                               disc_sharpness=base_scenario.disc_sharpness,
                               ambient_noise_db=base_scenario.ambient_noise_db, mic_gain_db=base_scenario.mic_gain_db))
    return specs


def simulate_calibration(out: str | os.PathLike, base_scenario, *, seed: int = 0, contact_s: float = 60.0,
                         workers: int = 2, progress: bool = True) -> Path:
    """Record the calibration job's passes on ``base_scenario`` into ``out`` (resumable)."""
    from afrg_estimator.dataset import DatasetRecorder
    from afrg_robot_sim import code_fingerprint
    from afrg_shared.config import to_dict

    from .collect import run_trials

    specs = plan_calibration(base_scenario, seed, contact_s)
    if not specs:
        raise CollectError("the calibration plan has no passes")
    out = Path(out)
    recorder = DatasetRecorder(out)
    check_or_write_manifest(out, {"format": "afrg-calibration", "simulator": code_fingerprint(), "seed": seed,
                                  "contact_s": contact_s, "base_scenario": to_dict(base_scenario),
                                  "trials": [s.name for s in specs]})
    settings = CollectSettings(workers=workers, force_limit_n=CALIBRATION_FORCE_LIMIT_N)
    run_trials(specs, recorder, base_scenario, settings, progress=progress, desc="calibration",
               metadata={"purpose": "calibration", "calibration_seed": seed})
    return out


__all__ = ["plan_calibration", "simulate_calibration", "CALIBRATION_FORCE_LIMIT_N"]


def calibrated_metrics(model_path: str | os.PathLike, heldout: str | os.PathLike, out: str | os.PathLike,
                       base_scenario, *, seed: int, calibrate_s: float, settings=None, free_speed=None,
                       progress: bool = True) -> dict:
    """Simulate ``calibrate_s`` of the calibration job on ``base_scenario`` (seed ``seed``, the
    calibration domain), calibrate the model on it (``afrg calibrate``'s code,
    :func:`afrg_estimator.calibrate.calibrate_file`) and evaluate the calibrated model on the
    recorded held-out trials ``heldout``. Returns the calibrated model's metrics with
    ``calibration`` (its record) and ``calibration_wall_s``; writes ``out/calibration`` (the
    recording), ``out/calibrated.pt`` and ``out/eval_calibrated/metrics.json``."""
    import time

    from afrg_estimator.calibrate import CalibrateSettings, calibrate_file
    from afrg_estimator.evaluate import evaluate_dataset

    out = Path(out)
    data = simulate_calibration(out / "calibration", base_scenario, seed=seed, contact_s=calibrate_s,
                                progress=progress)
    t0 = time.perf_counter()
    model, record = calibrate_file(model_path, data, out / "calibrated.pt", settings or CalibrateSettings(),
                                   progress=progress)
    wall = time.perf_counter() - t0
    metrics = evaluate_dataset(model, heldout, out / "eval_calibrated", plots=False, free_speed=free_speed)
    metrics.update(calibration={k: v for k, v in record.items() if k != "settings"}, calibration_wall_s=wall)
    return metrics


__all__ += ["calibrated_metrics"]
