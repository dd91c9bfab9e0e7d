"""Synthetic PSD-frame trials for tests and benchmarks (no audio, no encoder involved).

Each frame is a Gaussian peak whose bin position falls linearly with the force (a loaded tool
slows down), plus a weaker fixed resonance line and noise, min-max normalised like the
encoder's output. The force follows the paper's two collection modes: a ramp from 0 N to the
target (continuous) or a step to it (intermittent), with a little measurement noise.
"""

from __future__ import annotations

import numpy as np


def force_profile(mode: str, target_n: float, n_frames: int, rng: np.random.Generator,
                  noise_n: float = 0.03) -> np.ndarray:
    """Normal force per frame for one trial of ``mode`` (continuous | intermittent)."""
    t = np.linspace(0.0, 1.0, n_frames)
    if mode == "continuous":
        f = target_n * np.clip(t / 0.6, 0.0, 1.0)
    elif mode == "intermittent":
        f = np.where(t < 0.1, 0.0, target_n)
    else:
        raise ValueError(f"mode {mode!r} must be continuous or intermittent")
    return f + rng.normal(0.0, noise_n, n_frames)


def synth_frames(force_n: np.ndarray, rng: np.random.Generator, n_bins: int = 35,
                 peak_bin_at_zero: float = 28.0, bins_per_newton: float = 3.0, width_bins: float = 1.2,
                 noise: float = 0.08, lag_frames: int = 3) -> np.ndarray:
    """Frames ``(T, n_bins)`` in [0, 1] whose dominant peak tracks ``force_n`` (delayed by ``lag_frames``)."""
    force_n = np.asarray(force_n, dtype=float)
    lagged = np.concatenate([np.full(lag_frames, force_n[0]), force_n[: force_n.size - lag_frames]]) \
        if lag_frames else force_n
    centre = peak_bin_at_zero - bins_per_newton * lagged  # (T,)
    bins = np.arange(n_bins)[None, :]
    frames = np.exp(-0.5 * ((bins - centre[:, None]) / width_bins) ** 2)
    frames += 0.35 * np.exp(-0.5 * ((bins - 5.0) / 0.8) ** 2)  # a fixed resonance, weaker than the tool
    frames += noise * rng.random(frames.shape)
    lo = frames.min(axis=1, keepdims=True)
    hi = frames.max(axis=1, keepdims=True)
    return ((frames - lo) / np.where(hi > lo, hi - lo, 1.0)).astype(np.float32)


def synth_trials(n_trials: int, frames_per_trial: int, seed: int = 0, control_rate_hz: float = 100.0,
                 targets_n=(2.0, 3.0, 4.0, 5.0, 7.0), **frame_kwargs) -> list[dict]:
    """Trials in the :func:`afrg_estimator.stacks.build_stacks` format, alternating modes and targets."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_trials):
        mode = ("continuous", "intermittent")[i % 2]
        target = float(targets_n[(i // 2) % len(targets_n)])
        force = force_profile(mode, target, frames_per_trial, rng)
        times = 0.1 + np.arange(frames_per_trial) / control_rate_hz
        out.append({"frames": synth_frames(force, rng, **frame_kwargs), "frame_times_s": times,
                    "force_times_s": times.copy(), "force_n": force, "mode": mode, "target_n": target})
    return out
