"""Training statistics of a model file's confidence, fitted after training (`afrg model add-stats`).

The consistency check (:mod:`afrg_estimator.consistency`) needs the network's own estimates on
its training frames, so it is fitted on a written model file: `afrg train` does it right after
writing one (:func:`add_consistency_from_stacks`), and a model file made before the check
existed gets it from its training dataset here (:func:`add_stats`): the trials are encoded as
the model was trained (plain, or relative to the free speed for an ``afrg train --free-speed``
model), the file's PSDRegNet runs over them offline, and the threshold is fitted against the
file's baseline curve. The file is read and written back with only
``metadata["confidence"]["consistency"]`` and ``metadata["confidence_stats"]`` (the provenance)
changed, whatever other keys it carries; the network, the baseline and the rest stay as they are.

    afrg model add-stats --model M --dataset D [--out OUT] [--trial-every K]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

from afrg_shared.cli import Command

if TYPE_CHECKING:  # numpy and torch are imported where used: `afrg --help` loads this module
    import numpy as np

    from .consistency import Consistency

#: metadata key recording where and when the statistics were fitted.
PROVENANCE_KEY = "confidence_stats"


def consistency_of(bundle: Any, trials: "Iterable[tuple[np.ndarray, np.ndarray | None]]") -> "Consistency":
    """Fit the consistency check of a model file on training trials ``(frames, gap)`` in order:
    the file's PSDRegNet estimates every full stack (ungated), the frames' peaks go through the
    file's baseline curve."""
    import numpy as np

    from afrg_shared.spectrum import peak_frequencies

    from .consistency import fit_consistency
    from .core import PsdRegNetEstimator

    if not bundle.baseline or not bundle.baseline.get("curve_freq_hz"):
        raise ValueError(f"model file {bundle.path} holds no baseline curve for the consistency check")
    est = PsdRegNetEstimator(bundle, warmup_runs=0, min_confidence=0.0)
    enc = bundle.encoder_settings
    force, has, peak = [], [], []
    for frames, gap in trials:
        frames = np.asarray(frames, np.float32)
        f, v = est.run_offline(frames, gap)
        force.append(f)
        has.append(v)
        peak.append(peak_frequencies(frames, float(enc["f_start_hz"]), 1.0 / float(enc["window_s"])))
    if not force:
        raise ValueError("no training trial to fit the consistency check on")
    return fit_consistency(np.concatenate(force), np.concatenate(peak), np.concatenate(has),
                           bundle.baseline["curve_freq_hz"], bundle.baseline["curve_force_n"])


def dataset_trials(bundle: Any, dataset_path: str | os.PathLike, trial_every: int = 1):
    """``(frames, gap)`` of every ``trial_every``-th complete trial, in the model's encoding."""
    from afrg_audio.encoder import EncoderSettings

    from .dataset import iter_trials, trial_frames
    from .evaluate import model_free_speed

    settings = EncoderSettings.from_dict(bundle.encoder_settings)
    free_speed = model_free_speed(bundle)
    for i, trial in enumerate(iter_trials(dataset_path)):
        if i % trial_every == 0:
            d = trial_frames(trial, settings, free_speed)
            yield d["frames"], d["frame_gap"]


def stack_trials(stacks: Any):
    """``(frames, None)`` of every trial of a :class:`~afrg_estimator.stacks.StackSet`."""
    starts = stacks.trial_starts
    if starts is None:
        yield stacks.frames, None
        return
    for a, b in zip(starts[:-1], starts[1:]):
        yield stacks.frames[int(a):int(b)], None


def write_consistency(model_path: str | os.PathLike, check: "Consistency", provenance: dict,
                      out_path: str | os.PathLike | None = None) -> Path:
    """Rewrite the model file (or write ``out_path``) atomically with ``check`` recorded."""
    import torch

    from .confidence import METADATA_KEY
    from .consistency import RECORD_KEY
    from .modelfile import load_model

    src = Path(model_path)
    raw = torch.load(src, map_location="cpu", weights_only=True)
    meta = dict(raw.get("metadata") or {})
    record = dict(meta.get(METADATA_KEY) or {})
    record[RECORD_KEY] = check.to_dict()
    meta[METADATA_KEY] = record
    meta[PROVENANCE_KEY] = {**provenance, "base_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
                            "added_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    raw["metadata"] = meta
    out = Path(out_path) if out_path is not None else src
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(raw, tmp)
    os.replace(tmp, out)
    load_model(out)  # what was written loads
    return out


def add_consistency_from_stacks(model_path: str | os.PathLike, stacks: Any) -> Path:
    """`afrg train`'s step after writing the model file: fit the check on its training stacks."""
    from .modelfile import load_model

    check = consistency_of(load_model(model_path), stack_trials(stacks))
    return write_consistency(model_path, check, {"source": "afrg train", "n_trials": len(stacks.trial_names)})


def add_stats(model_path: str | os.PathLike, dataset_path: str | os.PathLike, out_path: str | os.PathLike | None = None,
              *, trial_every: int = 1) -> "tuple[Path, Consistency]":
    """Add the consistency check to a model file from its training dataset (every
    ``trial_every``-th trial); returns the written path and the check."""
    from .modelfile import load_model

    if trial_every < 1:
        raise ValueError(f"trial_every must be >= 1, got {trial_every}")
    bundle = load_model(model_path)
    check = consistency_of(bundle, dataset_trials(bundle, dataset_path, trial_every))
    out = write_consistency(model_path, check, {"source": "afrg model add-stats", "dataset_path": str(dataset_path),
                                                "trial_every": trial_every}, out_path)
    return out, check


def main(argv: Sequence[str]) -> int:
    """``afrg model add-stats``."""
    from .dataset import DatasetError
    from .modelfile import ModelFileError

    ap = argparse.ArgumentParser(prog="afrg model", description="model file maintenance")
    sub = ap.add_subparsers(dest="action", required=True)
    add = sub.add_parser("add-stats", help="add the confidence's training statistics (the consistency check) to "
                                           "a model file from its training dataset, without retraining")
    add.add_argument("--model", required=True, help="model file")
    add.add_argument("--dataset", required=True, help="the dataset the model was trained on")
    add.add_argument("--out", help="write here instead of rewriting --model in place")
    add.add_argument("--trial-every", type=int, default=1, help="use every K-th trial (default 1: all)")
    args = ap.parse_args(list(argv))
    try:
        out, check = add_stats(args.model, args.dataset, args.out, trial_every=args.trial_every)
    except (DatasetError, ModelFileError, OSError, ValueError) as exc:
        print(f"afrg model add-stats: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}: consistency threshold {check.threshold_n:.3f} N ({check.percentile:g}th percentile of "
          f"{check.n_frames} training estimates averaged over {check.smooth_frames})")
    return 0


MODEL_COMMAND = Command("model file maintenance: add-stats (the confidence's training statistics, no retraining)",
                        main)

__all__ = ["MODEL_COMMAND", "PROVENANCE_KEY", "add_consistency_from_stacks", "add_stats", "consistency_of",
           "dataset_trials", "main", "stack_trials", "write_consistency"]
