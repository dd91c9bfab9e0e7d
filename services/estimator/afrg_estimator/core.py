"""Streaming estimator core: one PSD frame in, one ``(force_n, valid)`` out. No Zenoh here.

:class:`PsdRegNetEstimator` keeps the last ``n`` frames as the columns of a ``(F, n)`` stack
(oldest first) and runs PSDRegNet on it per frame. It reports ``valid = False`` until the stack
is full, and again after a gap (a frame flagged ``gap``, or a tick that does not follow the
previous one), until ``n`` clean frames have refilled the stack: an estimate from a stack that
mixes audio from before and after a gap would be a guess.

Every estimate carries a confidence in [0, 1] and, when low, a reason
(:mod:`afrg_estimator.confidence`); below ``min_confidence`` the estimate is invalid too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Protocol

import numpy as np
import torch

from .confidence import (DEFAULT_MIN_CONFIDENCE, REASON_BELOW, ConfidenceRule, ConfidenceTracker, rate_estimates,
                         rate_frames, rule_from_bundle)
from afrg_shared.messages import MAX_FORCE_N

from .model import FusedPSDRegNet
from .modelfile import ModelBundle

#: The reason of an estimate while the stack (or the baseline's median) fills up.
FILLING_REASON = "frame stack filling"


@dataclass(frozen=True)
class Estimate:
    """One estimate; ``force_n`` is 0.0 and meaningless when ``valid`` is false for want of a
    full stack (it is the network's output when only the confidence is below ``min_confidence``)."""

    force_n: float
    valid: bool
    confidence: float = 1.0
    reason: str = ""


@dataclass(frozen=True)
class Pending:
    """A frame whose full stack waits for the network (:meth:`PsdRegNetEstimator.push`): the
    confidence and reason it was rated with."""

    confidence: float
    reason: str


def gated(force_n: float, confidence: float, reason: str, min_confidence: float) -> Estimate:
    """The estimate of a full stack: invalid when its confidence is below ``min_confidence``,
    or when the network's output is not a finite force a message can carry (``MAX_FORCE_N``)."""
    if not (math.isfinite(force_n) and abs(force_n) <= MAX_FORCE_N):
        return Estimate(0.0, False, 0.0, f"network output {force_n!r} is not a force")
    return Estimate(force_n, confidence >= min_confidence, confidence, reason)


class StreamingEstimator(Protocol):
    """What the service needs of an estimator (PSDRegNet and the baseline both provide it)."""

    name: str

    def reset(self) -> None: ...

    def step(self, psd: np.ndarray, gap: bool = False, tick: int | None = None) -> Estimate: ...


def set_intra_op_threads(n: int) -> None:
    """Use ``n`` intra-op threads in this process (``0`` keeps torch's default)."""
    if n < 0:
        raise ValueError(f"intra-op threads must be >= 0, got {n}")
    if n and torch.get_num_threads() != n:
        torch.set_num_threads(n)


class PsdRegNetEstimator:
    """PSDRegNet over a rolling stack of PSD frames.

    Parameters
    ----------
    bundle:
        A loaded model file (:func:`afrg_estimator.modelfile.load_model`).
    warmup_runs:
        Forward passes on a dummy stack at construction, so the first real frame does not pay
        for lazy allocations and kernel selection.
    fused:
        Run frames through :class:`~afrg_estimator.model.FusedPSDRegNet` (default; same
        function, ~25 % faster at batch 1) instead of the training module.
    min_confidence:
        Below it a full-stack estimate is invalid (0 never gates: the offline evaluation).
    confidence:
        The confidence rule (default: the model file's, a silent frame held for the stack).
    forward:
        The network to run (default: a fused copy of the bundle's): estimators of many cells
        share one (:mod:`afrg_estimator.batching`).
    """

    name = "psdregnet"

    def __init__(self, bundle: ModelBundle, warmup_runs: int = 20, fused: bool = True, *,
                 min_confidence: float = DEFAULT_MIN_CONFIDENCE, confidence: ConfidenceRule | None = None,
                 forward: torch.nn.Module | None = None) -> None:
        self.n_bins = bundle.n_bins
        self.stack_len = bundle.stack_len
        self._load(bundle, forward if forward is not None else fused_network(bundle) if fused else bundle.net)
        # (1, 1, F, n) tensor sharing memory with the numpy stack: no copy per frame
        self._stack = np.zeros((self.n_bins, self.stack_len), dtype=np.float32)
        self._input = torch.from_numpy(self._stack).view(1, 1, self.n_bins, self.stack_len)
        self._filled = 0
        self._last_tick: int | None = None
        self.min_confidence = float(min_confidence)
        self.confidence_rule = confidence or rule_from_bundle(bundle, hold_frames=self.stack_len)
        self._confidence = ConfidenceTracker(self.confidence_rule, max(REASON_BELOW, self.min_confidence))
        self.warmup(warmup_runs)

    def _load(self, bundle: ModelBundle, forward: torch.nn.Module) -> None:
        """Take the network, label scale and output map of ``bundle`` (``forward``: the network to run)."""
        self.bundle = bundle
        self.net = bundle.net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._forward = forward
        self._mean = float(bundle.label_mean_n)
        self._std = float(bundle.label_std_n)
        # a calibrated model's monotone output map (afrg_estimator.calibrate), or None
        self._map = None if not bundle.output_map else (np.asarray(bundle.output_map["x_n"], float),
                                                        np.asarray(bundle.output_map["y_n"], float))

    def use_model(self, bundle: ModelBundle, forward: torch.nn.Module) -> None:
        """Estimate with ``bundle`` (``forward``: its network, e.g. :func:`fused_network`) from the
        next frame on, keeping the stack, the tick and the confidence state: a hot swap between two
        frames, so no estimate goes invalid for it. Raises ``ValueError`` for a network of another
        input size (the stack could not be kept)."""
        if (bundle.n_bins, bundle.stack_len) != (self.n_bins, self.stack_len):
            raise ValueError(f"the new model takes {bundle.n_bins}x{bundle.stack_len} stacks, this estimator "
                             f"keeps {self.n_bins}x{self.stack_len}")
        self._load(bundle, forward)
        self.confidence_rule = rule_from_bundle(bundle, hold_frames=self.stack_len)
        self._confidence.rule = self.confidence_rule

    @property
    def forward_module(self) -> torch.nn.Module:
        """The network this estimator runs (``(B, 1, F, n)`` -> ``(B,)`` z-scores)."""
        return self._forward

    @property
    def stack(self) -> np.ndarray:
        """The ``(F, n)`` stack, oldest frame first (a view: copy it before the next push)."""
        return self._stack

    def warmup(self, runs: int) -> None:
        with torch.inference_mode():
            for _ in range(max(0, runs)):
                self._forward(self._input)

    def reset(self) -> None:
        self._filled = 0
        self._last_tick = None
        self._confidence.reset()

    @property
    def filled(self) -> int:
        """Clean frames in the stack (``stack_len`` when full)."""
        return self._filled

    def step(self, psd: np.ndarray, gap: bool = False, tick: int | None = None) -> Estimate:
        """Push one frame; estimate once the stack holds ``stack_len`` clean frames."""
        est = self.push(psd, gap, tick)
        if isinstance(est, Estimate):
            return est
        with torch.inference_mode():
            return self.finish(float(self._forward(self._input)[0]), est)

    def push(self, psd: np.ndarray, gap: bool = False, tick: int | None = None,
             scores: Mapping[str, np.ndarray] | None = None) -> Estimate | Pending:
        """:meth:`step` up to the network: the estimate when it needs none (gap, stack filling),
        else a :class:`Pending`: :attr:`stack` is then the network's input, and
        :meth:`finish` makes the estimate from its output. ``scores``: the frame's
        :func:`~afrg_estimator.confidence.frame_scores`, if rated together with other frames.
        Raises ``ValueError`` for a frame of the wrong shape or with NaN/Inf (state kept)."""
        psd = np.asarray(psd, dtype=np.float32)
        if psd.shape != (self.n_bins,):
            raise ValueError(f"a PSD frame must have shape ({self.n_bins},), got {psd.shape}")
        if not np.all(np.isfinite(psd)):
            raise ValueError("a PSD frame contains NaN or Inf")
        jumped = tick is not None and self._last_tick is not None and tick != self._last_tick + 1
        if gap or jumped:
            self.reset()
        self._last_tick = tick
        if gap:
            self._confidence.step(psd, gap=True)
            return Estimate(0.0, False, 0.0, "audio gap")
        conf, reason = self._confidence.step(psd, scores=scores)
        self._stack[:, :-1] = self._stack[:, 1:]  # numpy handles the overlapping copy
        self._stack[:, -1] = psd
        self._filled = min(self._filled + 1, self.stack_len)
        if self._filled < self.stack_len:
            return Estimate(0.0, False, 0.0, FILLING_REASON)
        return Pending(conf, reason)

    def finish(self, z: float, pending: Pending) -> Estimate:
        """The estimate of a frame :meth:`push` left ``pending``, from the network's z-score ``z``."""
        force = self.force_of(z * self._std + self._mean)
        return gated(force, *self._confidence.rate_estimate(force, pending.confidence, pending.reason),
                     self.min_confidence)

    def force_of(self, network_force_n):
        """The network's force through the model file's output map (the identity without one)."""
        if self._map is None:
            return network_force_n
        mapped = np.interp(network_force_n, *self._map)
        return float(mapped) if np.ndim(mapped) == 0 else mapped

    def run_offline(self, frames: np.ndarray, gap: np.ndarray | None = None, batch: int = 256, *,
                    with_confidence: bool = False) -> tuple[np.ndarray, ...]:
        """What :meth:`step` gives for every frame of a recording fed in order, in batches.

        Same stacks, same validity rule (``stack_len`` clean frames since the start or the last
        gap frame, and a confidence of at least ``min_confidence``), so the result equals the
        streaming one up to float rounding; an offline evaluation runs ~10x faster this way.
        Returns ``(force, valid)``, with ``with_confidence`` ``(force, valid, confidence)``
        (0 where the stack is not full). Leaves the streaming state reset.
        """
        frames = np.ascontiguousarray(frames, dtype=np.float32)
        n = len(frames)
        if frames.ndim != 2 or (n and frames.shape[1] != self.n_bins):
            raise ValueError(f"frames must have shape (N, {self.n_bins}), got {frames.shape}")
        gap = np.zeros(n, bool) if gap is None else np.asarray(gap, bool)
        idx = np.arange(n)
        last_gap = np.maximum.accumulate(np.where(gap, idx, -1)) if n else idx
        valid = idx - last_gap >= self.stack_len  # stack_len clean frames after the last gap
        conf, _ = rate_frames(self.confidence_rule, frames, gap)
        conf = np.where(valid, conf, 0.0)
        force = np.zeros(n)
        ends = np.flatnonzero(valid)
        window = np.arange(-self.stack_len + 1, 1)
        with torch.inference_mode():
            for i in range(0, ends.size, batch):
                sel = ends[i : i + batch]
                x = frames[sel[:, None] + window[None, :]].transpose(0, 2, 1)  # (B, F, n), oldest first
                z = self._forward(torch.from_numpy(np.ascontiguousarray(x)).unsqueeze(1)).reshape(-1)
                force[sel] = z.double().numpy() * self._std + self._mean
        self.reset()
        force = np.where(valid, self.force_of(force), 0.0)
        conf = rate_estimates(self.confidence_rule, frames, force, valid, conf)  # the consistency check
        valid = valid & (conf >= self.min_confidence)
        return (force, valid, conf) if with_confidence else (force, valid)


def fused_network(bundle: ModelBundle) -> torch.nn.Module:
    """The inference copy of a model file's network (:class:`~afrg_estimator.model.FusedPSDRegNet`)."""
    net = bundle.net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return FusedPSDRegNet(net)


def make_estimator(kind: str, bundle: ModelBundle, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> StreamingEstimator:
    """The estimator of ``kind`` (``psdregnet`` or ``baseline``) from one model file, both with
    the model file's confidence rule."""
    if kind == "psdregnet":
        return PsdRegNetEstimator(bundle, min_confidence=min_confidence)
    if kind == "baseline":
        from .baseline import PeakTrackingEstimator

        if not bundle.baseline:
            raise ValueError(f"model file {bundle.path} holds no fitted baseline")
        est = PeakTrackingEstimator.from_dict(bundle.baseline)
        est.set_confidence(rule_from_bundle(bundle, hold_frames=est.params.median_frames), min_confidence)
        return est
    raise ValueError(f"estimator kind {kind!r} must be psdregnet or baseline")
