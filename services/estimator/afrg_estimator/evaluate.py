"""Held-out evaluation: PSDRegNet and the baseline side by side (paper, "Force Estimation Performance").

Both estimators run as they would live (streaming, frame by frame, gaps honoured) over every
held-out trial; a pair is (measured force, estimate) at a frame where both estimators are valid
and a force sample backs the frame. Reported: RMSE, MAE, bias and RMSE per target level, plus the
paper's three plots (force distributions, residual histogram, estimate-vs-measured scatter with
outliers marked) as PNG, and ``metrics.json`` with at least ``rmse_n``, ``baseline_rmse_n`` and
``n_pairs``.

The estimators run ungated (``min_confidence = 0``), so the pairs and the error figures are those
of every full-stack frame, whatever its confidence; beside them ``metrics.json`` reports the mean
confidence, the fraction of pairs below ``min_confidence`` (what the service would publish
invalid) and the RMSE over the pairs above and below it (``confidence``, docs/estimator.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .confidence import DEFAULT_MIN_CONFIDENCE
from .stacks import label_frames

#: A residual farther than this many standard deviations from the mean is an outlier (plots).
OUTLIER_SIGMAS = 3.0


@dataclass
class Pairs:
    """Measured/estimated pairs of several estimators on the same frames."""

    measured_n: np.ndarray
    estimates_n: dict[str, np.ndarray]
    target_n: np.ndarray
    trial: np.ndarray
    trial_names: list[str] = field(default_factory=list)
    confidence: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.measured_n.size)


def run_streaming(estimator, frames: np.ndarray, gap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Feed a trial's frames in order; per frame ``(force_n, valid)``.

    An estimator with ``run_offline`` (PSDRegNet) computes the same in batches.
    """
    if hasattr(estimator, "run_offline"):
        return estimator.run_offline(frames, gap)
    estimator.reset()
    n = len(frames)
    gap = np.zeros(n, bool) if gap is None else np.asarray(gap, bool)
    force = np.zeros(n)
    valid = np.zeros(n, bool)
    for k in range(n):
        est = estimator.step(frames[k], gap=bool(gap[k]), tick=k)
        force[k], valid[k] = est.force_n, est.valid
    return force, valid


def run_rated(estimator, frames: np.ndarray, gap: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """As :func:`run_streaming`, plus the confidence of every frame: ``(force, valid, confidence)``."""
    if hasattr(estimator, "run_offline"):
        return estimator.run_offline(frames, gap, with_confidence=True)
    estimator.reset()
    n = len(frames)
    gap = np.zeros(n, bool) if gap is None else np.asarray(gap, bool)
    force, valid, conf = np.zeros(n), np.zeros(n, bool), np.zeros(n)
    for k in range(n):
        est = estimator.step(frames[k], gap=bool(gap[k]), tick=k)
        force[k], valid[k], conf[k] = est.force_n, est.valid, getattr(est, "confidence", 1.0)
    return force, valid, conf


def collect_pairs(estimators: Mapping[str, Any], trials: Iterable[Mapping[str, Any]], *,
                  max_label_gap_s: float = 0.05) -> Pairs:
    """Run every estimator over every trial and keep the frames where all are valid.

    ``trials`` are mappings as :func:`afrg_estimator.dataset.trial_frames` returns, plus
    ``target_n`` and ``name``.
    """
    measured, target, owner, names = [], [], [], []
    est_out: dict[str, list[np.ndarray]] = {name: [] for name in estimators}
    conf_out: dict[str, list[np.ndarray]] = {name: [] for name in estimators}
    for t_index, trial in enumerate(trials):
        frames = np.asarray(trial["frames"], np.float32)
        label, ok = label_frames(trial["frame_times_s"], trial["force_times_s"], trial["force_n"], max_label_gap_s)
        keep = ok.copy()
        outs, confs = {}, {}
        for name, est in estimators.items():
            f, v, c = run_rated(est, frames, trial.get("frame_gap"))
            outs[name], confs[name] = f, c
            keep &= v
        measured.append(label[keep])
        target.append(np.full(int(keep.sum()), float(trial.get("target_n", math.nan))))
        owner.append(np.full(int(keep.sum()), t_index))
        names.append(str(trial.get("name", f"trial_{t_index:04d}")))
        for name in estimators:
            est_out[name].append(outs[name][keep])
            conf_out[name].append(confs[name][keep])
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return Pairs(cat(measured), {k: cat(v) for k, v in est_out.items()}, cat(target),
                 cat(owner).astype(int), names, {k: cat(v) for k, v in conf_out.items()})


#: Confidence bins of :func:`confidence_metrics` (lower edges; the last bin includes 1).
CONFIDENCE_BINS = (0.0, 0.5, 0.9, 0.99)


def confidence_metrics(measured_n: np.ndarray, estimated_n: np.ndarray, confidence: np.ndarray,
                       min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> dict:
    """Mean confidence, fraction of pairs below ``min_confidence`` and the RMSE over the pairs at
    or above it and below it, and per confidence bin (does the confidence fall where the error grows?)."""
    m, e, c = (np.asarray(a, float) for a in (measured_n, estimated_n, confidence))
    r2 = (e - m) ** 2

    def rmse(sel: np.ndarray) -> float:
        return float(np.sqrt(np.mean(r2[sel]))) if sel.any() else math.nan

    below = c < min_confidence
    edges = list(CONFIDENCE_BINS) + [math.inf]
    bins = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (c >= lo) & (c < hi) if math.isfinite(hi) else c >= lo
        bins[f"{lo:g}"] = {"rmse_n": rmse(sel), "n_pairs": int(sel.sum())}
    return {"min_confidence": float(min_confidence), "mean": float(c.mean()) if c.size else math.nan,
            "fraction_below": float(below.mean()) if c.size else math.nan,
            "rmse_at_or_above_n": rmse(~below), "rmse_below_n": rmse(below), "by_bin": bins}


def error_metrics(measured_n: np.ndarray, estimated_n: np.ndarray, target_n: np.ndarray | None = None) -> dict:
    """RMSE, MAE, bias (estimate - measured) and, with targets, RMSE per target level."""
    m = np.asarray(measured_n, float)
    e = np.asarray(estimated_n, float)
    if m.shape != e.shape:
        raise ValueError(f"measured {m.shape} and estimated {e.shape} differ in shape")
    if m.size == 0:
        return {"rmse_n": math.nan, "mae_n": math.nan, "bias_n": math.nan, "n_pairs": 0, "per_target": {}}
    r = e - m
    out = {"rmse_n": float(np.sqrt(np.mean(r ** 2))), "mae_n": float(np.mean(np.abs(r))),
           "bias_n": float(np.mean(r)), "residual_std_n": float(np.std(r)), "n_pairs": int(m.size),
           "per_target": {}}
    if target_n is not None:
        t = np.asarray(target_n, float)
        for level in sorted({float(v) for v in t[np.isfinite(t)]}):
            sel = t == level
            out["per_target"][f"{level:g}"] = {"rmse_n": float(np.sqrt(np.mean(r[sel] ** 2))),
                                               "bias_n": float(np.mean(r[sel])), "n_pairs": int(sel.sum())}
    return out


def outliers(measured_n: np.ndarray, estimated_n: np.ndarray, sigmas: float = OUTLIER_SIGMAS) -> np.ndarray:
    r = np.asarray(estimated_n, float) - np.asarray(measured_n, float)
    if r.size < 2 or r.std() == 0:
        return np.zeros(r.size, bool)
    return np.abs(r - r.mean()) > sigmas * r.std()


def plot_results(out_dir: str | os.PathLike, pairs: Pairs, main: str = "psdregnet",
                 other: str | None = "baseline") -> list[Path]:
    """The paper's three figures as PNG files in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = pairs.measured_n
    est = pairs.estimates_n[main]
    others = [other] if other and other in pairs.estimates_n else []
    paths = []

    fig, ax = plt.subplots(figsize=(6, 4))
    lo, hi = (float(min(m.min(), est.min())), float(max(m.max(), est.max()))) if m.size else (0.0, 1.0)
    bins = np.linspace(lo, hi, 60) if hi > lo else 10
    ax.hist(m, bins=bins, alpha=0.5, label="measured", density=True)
    ax.hist(est, bins=bins, alpha=0.5, label=f"estimated ({main})", density=True)
    for name in others:
        ax.hist(pairs.estimates_n[name], bins=bins, histtype="step", label=f"estimated ({name})", density=True)
    ax.set_xlabel("normal force (N)")
    ax.set_ylabel("density")
    ax.set_title("(a) force distributions")
    ax.legend()
    paths.append(_save(fig, out / "force_distributions.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(est - m, bins=60, alpha=0.7, label=main)
    for name in others:
        ax.hist(pairs.estimates_n[name] - m, bins=60, histtype="step", label=name)
    ax.set_xlabel("residual: estimated - measured (N)")
    ax.set_ylabel("pairs")
    ax.set_title("(b) residuals")
    ax.legend()
    paths.append(_save(fig, out / "residual_histogram.png"))

    fig, ax = plt.subplots(figsize=(5, 5))
    bad = outliers(m, est)
    ax.scatter(m[~bad], est[~bad], s=3, alpha=0.4, label=main)
    ax.scatter(m[bad], est[bad], s=6, color="orange", label=f"outliers (> {OUTLIER_SIGMAS:g} sigma)")
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="x = y")
    ax.set_xlabel("measured force (N)")
    ax.set_ylabel("estimated force (N)")
    ax.set_title("(c) estimated vs measured")
    ax.legend()
    paths.append(_save(fig, out / "estimate_vs_measured.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def summarise(pairs: Pairs, main: str = "psdregnet", baseline: str = "baseline",
              min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> dict:
    """``metrics.json`` content: the main estimator's figures at top level, the baseline's beside;
    ``mean_confidence`` and ``fraction_below_min_confidence`` (and ``confidence``, the details)
    where the pairs carry confidences."""
    head = error_metrics(pairs.measured_n, pairs.estimates_n[main], pairs.target_n)
    out: dict[str, Any] = {"estimator": main, **head}
    if main in pairs.confidence:
        c = confidence_metrics(pairs.measured_n, pairs.estimates_n[main], pairs.confidence[main], min_confidence)
        out.update(mean_confidence=c["mean"], fraction_below_min_confidence=c["fraction_below"], confidence=c)
    if baseline in pairs.estimates_n:
        b = error_metrics(pairs.measured_n, pairs.estimates_n[baseline], pairs.target_n)
        if baseline in pairs.confidence:
            bc = confidence_metrics(pairs.measured_n, pairs.estimates_n[baseline], pairs.confidence[baseline],
                                    min_confidence)
            b.update(mean_confidence=bc["mean"], fraction_below_min_confidence=bc["fraction_below"], confidence=bc)
        out.update({"baseline_rmse_n": b["rmse_n"], "baseline_mae_n": b["mae_n"], "baseline_bias_n": b["bias_n"],
                    "baseline": b})
    out["trials"] = pairs.trial_names
    return out


def model_free_speed(bundle):
    """The ``FreeSpeedSettings`` a model trained with ``afrg train --free-speed`` wants, or None."""
    from afrg_audio.free_speed import FreeSpeedSettings
    from afrg_shared.config import load_config

    return None if bundle.free_speed is None else load_config(FreeSpeedSettings, data=bundle.free_speed, env={})


def evaluate_dataset(model_path: str | os.PathLike, dataset_path: str | os.PathLike, out_dir: str | os.PathLike,
                     *, plots: bool = True, free_speed=None, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> dict:
    """Evaluate a model file's PSDRegNet and baseline on a recorded held-out dataset; with
    ``free_speed`` (``FreeSpeedSettings``) on frames relative to the tool's free speed. The
    confidence figures count the pairs below ``min_confidence``."""
    from afrg_audio.encoder import EncoderSettings

    from .core import make_estimator
    from .dataset import iter_trials, trial_frames
    from .modelfile import load_model

    bundle = load_model(model_path)
    settings = EncoderSettings.from_dict(bundle.encoder_settings)
    if free_speed is None and bundle.free_speed is not None:
        free_speed = model_free_speed(bundle)  # the encoding the model was trained on
    # ungated: every full-stack frame is a pair, its confidence reported beside
    estimators = {"psdregnet": make_estimator("psdregnet", bundle, min_confidence=0.0)}
    if bundle.baseline:
        estimators["baseline"] = make_estimator("baseline", bundle, min_confidence=0.0)
    trials = []
    for trial in iter_trials(dataset_path):
        d = trial_frames(trial, settings, free_speed)
        d.update(target_n=trial.target_force_n, name=trial.name)
        trials.append(d)
    pairs = collect_pairs(estimators, trials)
    summary = summarise(pairs, min_confidence=min_confidence)
    summary.update(model=str(model_path), dataset=str(dataset_path),
                   free_speed=None if free_speed is None else dataclasses.asdict(free_speed),
                   free_speeds_hz=[t["free_speed_hz"] for t in trials if "free_speed_hz" in t] or None,
                   dataset_fingerprint_of_model=bundle.metadata.get("dataset_fingerprint"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if plots and len(pairs):
        summary["plots"] = [p.name for p in plot_results(out, pairs)]
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def format_summary(summary: Mapping[str, Any]) -> str:
    lines = [f"{'':<12}{'RMSE N':>9}{'MAE N':>9}{'bias N':>9}",
             f"{summary['estimator']:<12}{summary['rmse_n']:>9.3f}{summary['mae_n']:>9.3f}{summary['bias_n']:>9.3f}"]
    if "baseline" in summary:
        b = summary["baseline"]
        lines.append(f"{'baseline':<12}{b['rmse_n']:>9.3f}{b['mae_n']:>9.3f}{b['bias_n']:>9.3f}")
    for level, d in summary.get("per_target", {}).items():
        lines.append(f"  target {level} N: RMSE {d['rmse_n']:.3f} N over {d['n_pairs']} pairs")
    if "mean_confidence" in summary:
        c = summary["confidence"]
        lines.append(f"confidence: mean {c['mean']:.3f}, {c['fraction_below']:.2%} of pairs below "
                     f"{c['min_confidence']:g}")
    lines.append(f"{summary['n_pairs']} pairs")
    return "\n".join(lines)


__all__: Sequence[str] = ["Pairs", "collect_pairs", "confidence_metrics", "error_metrics", "evaluate_dataset",
                          "plot_results", "run_rated", "run_streaming", "summarise", "format_summary"]
