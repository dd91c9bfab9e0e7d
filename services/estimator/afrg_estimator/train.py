"""Training PSDRegNet with the paper's settings, and the model file it writes.

Settings (paper, Table "Training settings for PSDRegNet"): MSE loss, Adam, weight decay 1e-4,
80/20 train/validation split, 5 epochs, batch 64, initial lr 1e-4, ReduceLROnPlateau(factor
0.5, patience 5) on the validation loss; labels z-scored with the training split's mean/std.
Runs are reproducible: one seed drives the split, the initial weights, the batch order and
dropout, and on CPU with a fixed thread count the result is bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from afrg_shared.config import section, setting

from .confidence import METADATA_KEY as CONFIDENCE_KEY
from .model import PSDRegNet
from .stacks import StackSet


@dataclass(frozen=True)
class TrainSettings:
    """The ``[train]`` section: the paper's values are the defaults."""

    epochs: int = setting(5, lo=1, hi=10_000)
    batch_size: int = setting(64, lo=1, hi=65_536)
    learning_rate: float = setting(1e-4, lo=1e-8, hi=1.0)
    weight_decay: float = setting(1e-4, lo=0.0, hi=1.0)
    val_fraction: float = setting(0.2, lo=0.0, hi=0.9)
    split: str = setting("random", choices=("random", "trial"),
                         help="random: stacks drawn at random (the paper); trial: whole trials held out")
    scheduler_factor: float = setting(0.5, lo=0.01, hi=0.99)
    scheduler_patience: int = setting(5, lo=0, hi=1000)
    seed: int = setting(0, lo=0, hi=2**31 - 1)
    intra_op_threads: int = setting(0, lo=0, hi=256, help="0 = torch default (all cores)")
    stack_stride: int = setting(1, lo=1, hi=1000,
                                help="use every k-th stack (1 = all, the paper); trades data for time")
    eval_batch_size: int = setting(1024, lo=1, hi=65_536)


@dataclass(frozen=True)
class TrainConfig:
    """Configuration of `afrg train` (a cell TOML file may carry the [train] section)."""

    train: TrainSettings = section(TrainSettings)


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    val_loss: float
    learning_rate: float
    seconds: float


@dataclass
class TrainResult:
    """A trained network with what is needed to undo the label z-score."""

    net: PSDRegNet
    label_mean_n: float
    label_std_n: float
    train_index: np.ndarray
    val_index: np.ndarray
    history: list[EpochRecord] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def final_train_loss(self) -> float:
        return self.history[-1].train_loss if self.history else math.nan

    @property
    def final_val_loss(self) -> float:
        return self.history[-1].val_loss if self.history else math.nan


def split_indices(stacks: StackSet, settings: TrainSettings, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation stack indices (after ``stack_stride``)."""
    usable = np.arange(0, len(stacks), settings.stack_stride)
    if settings.val_fraction == 0:
        return rng.permutation(usable), usable[:0]
    if settings.split == "trial":
        trials = np.unique(stacks.trial_of_stack[usable])
        if trials.size < 2:
            raise ValueError("split='trial' needs at least two trials")
        n_val = max(1, int(round(settings.val_fraction * trials.size)))
        val_trials = rng.choice(trials, size=n_val, replace=False)
        is_val = np.isin(stacks.trial_of_stack[usable], val_trials)
        return rng.permutation(usable[~is_val]), usable[is_val]
    perm = rng.permutation(usable)
    n_val = int(round(settings.val_fraction * perm.size))
    return perm[n_val:], np.sort(perm[:n_val])


def _mse(net: PSDRegNet, stacks: StackSet, index: np.ndarray, z_labels: np.ndarray, batch: int) -> float:
    if index.size == 0:
        return math.nan
    net.eval()
    total = 0.0
    with torch.inference_mode():
        for i in range(0, index.size, batch):
            sel = index[i : i + batch]
            pred = net(torch.from_numpy(stacks.gather(sel)))
            total += float(((pred - torch.from_numpy(z_labels[sel])) ** 2).sum())
    return total / index.size


def train_psdregnet(stacks: StackSet, settings: TrainSettings = TrainSettings(), *, progress: bool = True,
                    on_epoch: Callable[[EpochRecord], None] | None = None) -> TrainResult:
    """Train PSDRegNet on ``stacks`` with ``settings``; see the module docstring."""
    if len(stacks) < 2:
        raise ValueError(f"need at least 2 stacks to train, got {len(stacks)}")
    if settings.intra_op_threads:
        torch.set_num_threads(settings.intra_op_threads)
    rng = np.random.default_rng(settings.seed)
    torch.manual_seed(settings.seed)
    train_idx, val_idx = split_indices(stacks, settings, rng)
    if train_idx.size == 0:
        raise ValueError("the training split is empty")
    labels = stacks.labels_n.astype(np.float64)
    mean = float(labels[train_idx].mean())
    std = float(labels[train_idx].std())
    if not std > 1e-9:
        std = 1.0  # constant labels: nothing to scale, and no division by zero
    z = ((labels - mean) / std).astype(np.float32)

    # channels-last activations take oneDNN's faster convolution kernels: about half the time
    # per batch on this CPU (docs/estimator.md); the weights go back to the default layout below
    net = PSDRegNet(n_bins=stacks.n_bins, stack_len=stacks.stack_len).to(memory_format=torch.channels_last)
    optimiser = torch.optim.Adam(net.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, mode="min", factor=settings.scheduler_factor,
                                                           patience=settings.scheduler_patience)
    loss_fn = nn.MSELoss()
    history: list[EpochRecord] = []
    n_batches = math.ceil(train_idx.size / settings.batch_size)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=settings.epochs * n_batches, unit="batch", desc="train", dynamic_ncols=True)
    started = time.perf_counter()
    try:
        for epoch in range(1, settings.epochs + 1):
            t0 = time.perf_counter()
            net.train()
            order = train_idx[rng.permutation(train_idx.size)]
            total, seen = 0.0, 0
            for b in range(n_batches):
                sel = order[b * settings.batch_size : (b + 1) * settings.batch_size]
                if sel.size < 2:
                    continue  # BatchNorm cannot train on a batch of one
                x = torch.from_numpy(stacks.gather(sel))
                y = torch.from_numpy(z[sel])
                optimiser.zero_grad(set_to_none=True)
                loss = loss_fn(net(x), y)
                loss.backward()
                optimiser.step()
                total += loss.item() * sel.size
                seen += sel.size
                if bar is not None:
                    bar.update(1)
                    if b % 20 == 0:
                        bar.set_postfix(epoch=epoch, loss=f"{total / max(seen, 1):.4f}")
            train_loss = total / max(seen, 1)
            val_loss = _mse(net, stacks, val_idx, z, settings.eval_batch_size)
            scheduler.step(val_loss if math.isfinite(val_loss) else train_loss)
            rec = EpochRecord(epoch, train_loss, val_loss, optimiser.param_groups[0]["lr"], time.perf_counter() - t0)
            history.append(rec)
            if bar is not None:
                bar.set_postfix(epoch=epoch, train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
            if on_epoch is not None:
                on_epoch(rec)
    finally:
        if bar is not None:
            bar.close()
    net = net.to(memory_format=torch.contiguous_format).eval()
    return TrainResult(net, mean, std, train_idx, val_idx, history, time.perf_counter() - started)


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "torch": str(torch.__version__), "numpy": str(np.__version__)}
    for pkg in ("afrg-estimator", "afrg-audio", "afrg-shared"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


def training_metadata(result: TrainResult, stacks: StackSet, settings: TrainSettings,
                      extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What the model file records about how it was made."""
    return {
        "seed": settings.seed,
        "dataset_fingerprint": stacks.fingerprint(),
        "final_train_loss": result.final_train_loss,
        "final_val_loss": result.final_val_loss,
        "history": [dataclasses.asdict(h) for h in result.history],
        "n_stacks": len(stacks),
        "n_train": int(result.train_index.size),
        "n_val": int(result.val_index.size),
        "n_trials": len(stacks.trial_names),
        "train_seconds": result.seconds,
        "intra_op_threads": torch.get_num_threads(),
        "settings": dataclasses.asdict(settings),
        "versions": versions(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **(extra or {}),
    }


def train_and_save(stacks: StackSet, out_path: str | os.PathLike, encoder_settings: Any,
                   settings: TrainSettings = TrainSettings(), *, progress: bool = True,
                   extra_metadata: dict[str, Any] | None = None) -> tuple[Path, TrainResult]:
    """Train PSDRegNet, fit the baseline on the same training split, write one model file."""
    from .baseline import PeakTrackerParams, fit_baseline
    from .modelfile import save_model, settings_dict

    enc = settings_dict(encoder_settings)
    result = train_psdregnet(stacks, settings, progress=progress)
    df_hz = 1.0 / float(enc["window_s"])
    baseline = fit_baseline(stacks, PeakTrackerParams(f_start_hz=float(enc["f_start_hz"]), df_hz=df_hz),
                            which=result.train_index)
    meta = training_metadata(result, stacks, settings, extra_metadata)
    meta[CONFIDENCE_KEY] = confidence_record(stacks, result.train_index, float(enc["f_start_hz"]), df_hz)
    path = save_model(out_path, result.net, label_mean_n=result.label_mean_n, label_std_n=result.label_std_n,
                      encoder_settings=enc, baseline=baseline.to_dict(), metadata=meta)
    from .stats import add_consistency_from_stacks  # needs the written network's estimates

    return add_consistency_from_stacks(path, stacks), result


def confidence_record(stacks: StackSet, train_index: np.ndarray, f_start_hz: float, df_hz: float) -> dict:
    """``metadata["confidence"]``: the peak-frequency range and frame statistics of the newest
    frames of the training stacks (:func:`afrg_estimator.confidence.training_record`)."""
    from .confidence import training_record

    ends = np.unique(stacks.end_index[np.asarray(train_index, int)]) if len(train_index) else stacks.end_index
    return training_record(stacks.frames[ends], f_start_hz, df_hz)


def dataset_free_speed_hz(dataset_path: str | os.PathLike, encoder_settings: Any) -> float | None:
    """The training cell's free-running rotation frequency: the median over the trials of the
    reference the audio service would measure in their free phases (``afrg_audio.free_speed``);
    None when no trial has a robot log to tell the phases by. The audio service needs it as
    ``audio.free_speed.nominal_hz`` to encode relative to the free speed for this model."""
    import numpy as np

    from afrg_audio.free_speed import FreeSpeedSettings

    from .dataset import DatasetError, iter_trials, trial_free_speed

    measured = []
    for trial in iter_trials(dataset_path):
        try:
            reference = trial_free_speed(trial, encoder_settings.hop_samples, FreeSpeedSettings(measure=True))
        except DatasetError:
            continue
        if reference is not None:
            measured.append(reference.hz)
    return float(np.median(measured)) if measured else None


def dataset_manifest(dataset_path: str | os.PathLike) -> dict | None:
    """The collection's ``collect.json`` (protocol, seed, units, simulator code version) for the
    model file, or None for a dataset without one (a real recording, a single trial file)."""
    import json

    file = Path(dataset_path) / "collect.json"
    try:
        return json.loads(file.read_text()) if file.is_file() else None
    except (OSError, json.JSONDecodeError):
        return None


def stacks_from_dataset(dataset_path: str | os.PathLike, encoder_settings: Any, stack_len: int,
                        free_speed: Any = None) -> StackSet:
    """Frames of every complete trial through the audio service's encoder, then stacks; with
    ``free_speed`` (``FreeSpeedSettings``) each trial's frames are relative to its own tool's
    free-running speed, as the audio service encodes them live with ``correct = true``."""
    from .dataset import iter_trials, trial_frames
    from .stacks import build_stacks

    trials, names = [], []
    for trial in iter_trials(dataset_path):
        trials.append(trial_frames(trial, encoder_settings, free_speed))
        names.append(trial.name)
    return build_stacks(trials, stack_len=stack_len, names=names)


def recalibrate_linear(model_path: str | os.PathLike, dataset_path: str | os.PathLike, out_path: str | os.PathLike,
                       *, trial_every: int = 3) -> tuple[Path, float, float]:
    """Least-squares linear recalibration of PSDRegNet's output on training data (beyond the paper).

    A short training run leaves the network shrunk towards the label mean (over-estimating low
    forces, under-estimating high ones). ``force = a * estimate + b`` is fitted on the frames in
    contact (``truth/in_contact``, or a measured force above 0.5 N) of every ``trial_every``-th
    trial of the *training* dataset, and folded exactly into the model file's label mean/std
    (``mean' = a * mean + b``, ``std' = a * std``): the file format and the service are unchanged.
    Returns ``(path, a, b)``.
    """
    from afrg_audio.encoder import EncoderSettings

    from .core import PsdRegNetEstimator
    from .dataset import iter_trials, trial_frames
    from .modelfile import load_model, save_model
    from .stacks import label_frames

    bundle = load_model(model_path)
    enc = EncoderSettings.from_dict(bundle.encoder_settings)
    est = PsdRegNetEstimator(bundle, warmup_runs=0)
    preds, labels = [], []
    for i, trial in enumerate(iter_trials(dataset_path)):
        if i % trial_every:
            continue
        d = trial_frames(trial, enc)
        force, valid = est.run_offline(d["frames"], d["frame_gap"])
        label, ok = label_frames(d["frame_times_s"], d["force_times_s"], d["force_n"], 0.05)
        if "in_contact" in trial.truth:
            contact = np.interp(d["frame_times_s"], trial.truth["t_s"], trial.truth["in_contact"]) > 0.5
        else:
            contact = label > 0.5
        keep = valid & ok & contact
        preds.append(force[keep])
        labels.append(label[keep])
    x, y = np.concatenate(preds), np.concatenate(labels)
    if x.size < 100:
        raise ValueError(f"only {x.size} frames in contact to recalibrate on")
    a, b = np.polyfit(x, y, 1)
    meta = dict(bundle.metadata)
    meta["output_calibration"] = {"a": float(a), "b": float(b), "frames": int(x.size), "trial_every": trial_every,
                                  "dataset_path": str(dataset_path),
                                  "label_mean_n_before": bundle.label_mean_n, "label_std_n_before": bundle.label_std_n}
    path = save_model(out_path, bundle.net, label_mean_n=a * bundle.label_mean_n + b, label_std_n=a * bundle.label_std_n,
                      encoder_settings=bundle.encoder_settings, baseline=bundle.baseline, metadata=meta)
    return path, float(a), float(b)
