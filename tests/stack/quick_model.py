"""A small PSDRegNet model trained on the simulated cell, for stack tests that need acoustic
feedback before the shipped model (``afrg_estimator/models/psdregnet.pt``) exists.

The recording drives :class:`afrg_robot_sim.cell.SimulatedCell` with the simulator's own
:class:`~afrg_robot_sim.drive.FixedPointDriver`: an approach through the air, force steps, a
lift-off and steps again (labels 0..6 N, contact and no contact), recording audio chunks and the
F/T wrench with the estimator's :class:`~afrg_estimator.dataset.DatasetRecorder`, then trains
with ``afrg train``'s code path (4 epochs, lr 1e-3, every 2nd stack; ~20-50 s on two cores).
Accuracy is modest (validation z-scored MSE ~0.18; a 3 N job grinds at ~3.7 N true force); the
fault tests need an estimator that answers every frame, reads ~0 N in the air and follows
contact well enough for a job to really grind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: per trial: (segment seconds, force target N, or None for lifting off into the air)
SCHEDULES = (
    ((2.0, 1.0), (1.5, 3.0), (1.0, None), (2.0, 5.0), (1.5, 2.0)),
    ((2.0, 2.0), (1.5, 4.0), (1.0, None), (2.0, 6.0), (1.5, 3.0)),
    ((2.0, 0.7), (1.5, 2.5), (1.0, None), (2.0, 4.5), (1.5, 3.5)),
)
LIFT_SPEED_M_S = 0.01


def shipped_model() -> Path | None:
    """The shipped model file if it exists (preferred over a quick one)."""
    try:
        from afrg_estimator.modelfile import default_model_path
    except ImportError:
        return None
    path = default_model_path()
    return Path(path) if path is not None and Path(path).exists() else None


def record_dataset(out_dir: Path, seed: int = 3) -> Path:
    from afrg_estimator.dataset import DatasetRecorder
    from afrg_robot_sim.cell import Scenario, SimulatedCell
    from afrg_robot_sim.drive import FixedPointDriver

    rec = DatasetRecorder(out_dir, metadata={"scenario": "default aa6061", "purpose": "stack tests"})
    for i, schedule in enumerate(SCHEDULES):
        cell = SimulatedCell(Scenario(material="aa6061", seed=seed + i), control_rate_hz=100.0)
        driver = FixedPointDriver(cell, target_force_n=schedule[0][1])
        approach_speed = driver.approach_speed_m_s
        obs = cell.reset()
        targets = [f for _, f in schedule if f is not None]
        with rec.begin_trial(f"trial_{i:04d}", mode="continuous", target_force_n=float(np.mean(targets)),
                             audio_sample_rate_hz=cell.sample_rate_hz) as writer:
            for seconds, force in schedule:
                if force is None:  # lift off: the driver's approach, reversed, until re-armed
                    driver.contact, driver.approach_speed_m_s, driver.target_force_n = False, -LIFT_SPEED_M_S, 1e3
                else:
                    if driver.approach_speed_m_s < 0:  # back down after a lift
                        driver.contact, driver._integral = False, 0.0
                        driver.approach_speed_m_s = approach_speed
                    driver.target_force_n = force
                for _ in range(int(round(seconds * cell.control_rate_hz))):
                    obs = cell.step(driver.command(obs))
                    writer.record(audio=obs.audio, wrench=obs.wrench, truth=obs.truth)
    return out_dir


def train_quick_model(work_dir: Path, epochs: int = 4) -> Path:
    """Record the staircase dataset under ``work_dir`` and train a model file there."""
    from afrg_estimator.cli import _run_train

    dataset = record_dataset(work_dir / "dataset")
    out = work_dir / "quick.pt"
    code = _run_train(["--dataset", str(dataset), "--out", str(out), "--no-progress", "--seed", "1",
                       "--set", f"train.epochs={epochs}", "--set", "train.learning_rate=1e-3",
                       "--set", "train.stack_stride=2", "--threads", "1"])
    if code != 0:
        raise RuntimeError(f"afrg train exited {code}")
    return out
