"""Training examples: stacks of ``n`` consecutive PSD frames labelled with the measured force.

A stack ends at frame ``k`` of a trial and holds frames ``k-n+1 .. k`` as columns (oldest
first); its label is the measured normal force at the end time of frame ``k`` (the paper's
"force measured by the F/T sensor at time t_i"). Stacks never straddle two trials.

The frames of all trials are kept once, concatenated, and stacks are gathered on demand
(:meth:`StackSet.gather`): 140,000 materialised 35 x 40 stacks would take 780 MB, the frames
they are cut from take 20 MB.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .model import STACK_LEN


def label_frames(frame_times_s: np.ndarray, force_times_s: np.ndarray, force_n: np.ndarray,
                 max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Measured force at each frame end time, and whether a force sample backs it.

    The force is linearly interpolated between the two log samples around the frame time
    (exact when the clocks share ticks, as in the simulator); a frame outside the log, or
    farther than ``max_gap_s`` from the nearest force sample, gets ``ok = False``.
    """
    frame_times_s = np.asarray(frame_times_s, dtype=float)
    force_times_s = np.asarray(force_times_s, dtype=float)
    force_n = np.asarray(force_n, dtype=float)
    if force_times_s.ndim != 1 or force_times_s.shape != force_n.shape:
        raise ValueError(f"force times {force_times_s.shape} and values {force_n.shape} must be "
                         "1-D of the same length")
    if force_times_s.size == 0:
        return np.zeros(frame_times_s.shape), np.zeros(frame_times_s.shape, dtype=bool)
    if np.any(np.diff(force_times_s) < 0):
        raise ValueError("force timestamps must be non-decreasing")
    labels = np.interp(frame_times_s, force_times_s, force_n)
    idx = np.clip(np.searchsorted(force_times_s, frame_times_s), 1, max(force_times_s.size - 1, 1))
    nearest = np.minimum(np.abs(force_times_s[idx - 1] - frame_times_s),
                         np.abs(force_times_s[np.minimum(idx, force_times_s.size - 1)] - frame_times_s))
    inside = (frame_times_s >= force_times_s[0] - 1e-9) & (frame_times_s <= force_times_s[-1] + 1e-9)
    return labels, inside & (nearest <= max_gap_s) & np.isfinite(labels)


@dataclass
class StackSet:
    """All stacks of a dataset, gathered lazily from the concatenated frames.

    Attributes
    ----------
    frames:
        ``(T, F)`` float32, every trial's frames one after another.
    end_index:
        ``(N,)`` index into ``frames`` of each stack's newest frame.
    labels_n:
        ``(N,)`` measured force of each stack (newtons).
    trial_of_stack:
        ``(N,)`` index into ``trial_names`` of each stack.
    """

    frames: np.ndarray
    end_index: np.ndarray
    labels_n: np.ndarray
    trial_of_stack: np.ndarray
    trial_names: list[str] = field(default_factory=list)
    stack_len: int = STACK_LEN
    #: ``(n_trials + 1,)`` index into ``frames`` where each trial's frames begin (and the end)
    trial_starts: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.end_index.size)

    @property
    def n_bins(self) -> int:
        return int(self.frames.shape[1])

    def gather(self, which: np.ndarray | slice | None = None) -> np.ndarray:
        """Stacks ``(len(which), F, n)`` float32 for the given stack indices (all if None)."""
        ends = self.end_index if which is None else self.end_index[which]
        rows = ends[:, None] + np.arange(-self.stack_len + 1, 1)[None, :]  # (B, n), oldest first
        return np.ascontiguousarray(self.frames[rows].transpose(0, 2, 1))

    @property
    def X(self) -> np.ndarray:
        """All stacks materialised, ``(N, F, n)`` (memory heavy for big sets)."""
        return self.gather()

    def subset(self, which: np.ndarray) -> "StackSet":
        return StackSet(self.frames, self.end_index[which], self.labels_n[which],
                        self.trial_of_stack[which], self.trial_names, self.stack_len, self.trial_starts)

    def trial_frame_range(self, trial: int) -> tuple[int, int]:
        """``[start, stop)`` rows of ``frames`` that belong to trial number ``trial``."""
        if self.trial_starts is None:
            raise ValueError("this StackSet does not know its trial boundaries")
        return int(self.trial_starts[trial]), int(self.trial_starts[trial + 1])

    def fingerprint(self) -> str:
        """SHA-256 over frames, stack ends and labels: what the model was trained on."""
        h = hashlib.sha256()
        for arr in (self.frames, self.end_index, self.labels_n):
            a = np.ascontiguousarray(arr)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        return h.hexdigest()


def build_stacks(trials: Sequence[Mapping[str, np.ndarray]], stack_len: int = STACK_LEN,
                 max_label_gap_s: float = 0.05, names: Sequence[str] | None = None) -> StackSet:
    """Stacks and labels from per-trial PSD frames and force logs.

    Parameters
    ----------
    trials:
        One mapping per trial with ``frames`` ``(T, F)`` (encoder output, in order),
        ``frame_times_s`` ``(T,)`` (end time of each frame's window), ``force_times_s`` and
        ``force_n`` (the measured normal force log). Optional ``frame_gap`` ``(T,)`` bool
        marks frames whose audio had a gap; no stack contains such a frame.
    stack_len:
        Frames per stack (``n``; the paper's 40).
    max_label_gap_s:
        A frame farther than this from every force sample gets no label.
    """
    if stack_len < 1:
        raise ValueError(f"stack_len must be >= 1, got {stack_len}")
    all_frames, ends, labels, owners = [], [], [], []
    offset = 0
    starts = [0]
    n_bins = None
    names = list(names) if names is not None else [f"trial_{i:04d}" for i in range(len(trials))]
    if len(names) != len(trials):
        raise ValueError(f"{len(names)} names for {len(trials)} trials")
    for t_index, trial in enumerate(trials):
        frames = np.asarray(trial["frames"], dtype=np.float32)
        if frames.ndim != 2:
            raise ValueError(f"{names[t_index]}: frames must be (T, F), got {frames.shape}")
        if n_bins is None:
            n_bins = frames.shape[1]
        elif frames.shape[1] != n_bins:
            raise ValueError(f"{names[t_index]}: {frames.shape[1]} bins, earlier trials have {n_bins}")
        if not np.all(np.isfinite(frames)):
            raise ValueError(f"{names[t_index]}: frames contain NaN or Inf")
        times = np.asarray(trial["frame_times_s"], dtype=float)
        if times.shape != (frames.shape[0],):
            raise ValueError(f"{names[t_index]}: {times.shape[0]} frame times for {frames.shape[0]} frames")
        label, ok = label_frames(times, trial["force_times_s"], trial["force_n"], max_label_gap_s)
        gap = trial.get("frame_gap")
        # a stack ending at k is usable when frames k-n+1..k have no gap and k has a label
        gap_frames = np.asarray(gap, dtype=bool) if gap is not None else np.zeros(len(frames), bool)
        gaps_before = np.concatenate([[0], np.cumsum(gap_frames)])
        k = np.arange(stack_len - 1, frames.shape[0])
        clean = (gaps_before[k + 1] - gaps_before[k + 1 - stack_len]) == 0
        usable = k[clean & ok[k]]
        all_frames.append(frames)
        ends.append(usable + offset)
        labels.append(label[usable])
        owners.append(np.full(usable.size, t_index, dtype=np.int32))
        offset += frames.shape[0]
        starts.append(offset)
    if not all_frames:
        raise ValueError("no trials given")
    return StackSet(frames=np.concatenate(all_frames).astype(np.float32),
                    end_index=np.concatenate(ends).astype(np.int64),
                    labels_n=np.concatenate(labels).astype(np.float32),
                    trial_of_stack=np.concatenate(owners),
                    trial_names=names, stack_len=stack_len, trial_starts=np.asarray(starts, np.int64))
