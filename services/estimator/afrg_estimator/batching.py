"""Many cells, one network: per-cell frame stacks, one forward pass per batch. No Zenoh here.

:class:`CellEstimators` keeps one streaming estimator per cell (its 40-frame stack, gap rule and
confidence; :class:`~afrg_estimator.core.PsdRegNetEstimator` instances sharing one network) and
turns a batch of ``(cell, PsdFrame)`` into one ``ForceEstimate`` per frame with a single forward
pass over every stack that is full. A frame that cannot be used (another encoder's band, a
non-finite value) gets an invalid estimate and resets only its own cell. Because the network
gives each sample what it gives that sample alone (``FusedPSDRegNet``), a cell's estimates do
not depend on which other cells share its batches: they are bit for bit those of the same
frames fed one by one (the single-cell service is this code with one cell).

Hot swap: :meth:`CellEstimators.prepare_swap` checks and warms up another model file beside the
running one (any thread); :meth:`CellEstimators.apply_swap`, run on the batcher's thread between
two batches (:meth:`FrameBatcher.call`), switches every cell to it, each keeping its stack, so no
frame is dropped and no estimate goes invalid. Every ``ForceEstimate`` names its model.

:class:`FrameBatcher` decides what a batch is. Frames are queued as they arrive (any thread);
a batch opens with the oldest queued frame and closes as soon as every *expected* cell has a
frame in it, when it holds ``max_batch`` frames, or ``deadline_s`` after it opened, whichever
comes first. Expected are the cells that sent a frame and have not since missed a deadline or
vanished (:meth:`FrameBatcher.vanish`): a cell whose frame is late holds the others up at most
once, for one deadline, and is not waited for again until its next frame arrives. One cell
alone is never waited for: its batch closes on arrival.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from afrg_shared.messages import ForceEstimate, PsdFrame

from .confidence import frame_scores
from .core import Estimate, Pending, PsdRegNetEstimator, StreamingEstimator, make_estimator
from .modelfile import ModelBundle

#: The reason of the invalid estimate a frame from an encoder with another band gets.
BAND_REASON = "frame band differs from the model's"


class FrameBandMismatch(ValueError):
    """A PSD frame from an encoder whose band differs from the model's."""


@dataclass(frozen=True)
class FrameBand:
    """The PSD band a model was trained on: frames must have exactly it."""

    f_start_hz: float
    df_hz: float
    n_bins: int

    @classmethod
    def of(cls, bundle: ModelBundle) -> "FrameBand":
        enc = bundle.encoder_settings
        return cls(float(enc["f_start_hz"]), 1.0 / float(enc["window_s"]), int(enc["n_bins"]))

    def check(self, frame: PsdFrame) -> None:
        """Raise :class:`FrameBandMismatch` naming every field where ``frame`` differs."""
        problems = []
        if not math.isclose(frame.f_start_hz, self.f_start_hz, rel_tol=1e-9, abs_tol=1e-9):
            problems.append(f"f_start_hz: frame={frame.f_start_hz} model={self.f_start_hz}")
        if not math.isclose(frame.df_hz, self.df_hz, rel_tol=1e-9, abs_tol=1e-9):
            problems.append(f"df_hz: frame={frame.df_hz} model={self.df_hz}")
        if frame.psd.shape[0] != self.n_bins:
            problems.append(f"n_bins: frame={frame.psd.shape[0]} model={self.n_bins}")
        if problems:
            raise FrameBandMismatch("PSD frame does not match the model's encoder settings: " + "; ".join(problems))


def estimator_factory(kind: str, bundle: ModelBundle, min_confidence: float,
                      warmup_runs: int = 0) -> Callable[[], StreamingEstimator]:
    """Make the per-cell estimators of ``kind``: PSDRegNet ones share one network (warmed up once)."""
    if kind != "psdregnet":
        return lambda: make_estimator(kind, bundle, min_confidence)
    forward = PsdRegNetEstimator(bundle, warmup_runs=warmup_runs, min_confidence=min_confidence).forward_module
    return lambda: PsdRegNetEstimator(bundle, warmup_runs=0, min_confidence=min_confidence, forward=forward)


class SwapRefused(ValueError):
    """A model the running estimator will not swap to; the message says why (the old one stays)."""


@dataclass(frozen=True)
class PreparedSwap:
    """A model loaded and warmed up beside the running one, ready for :meth:`CellEstimators.apply_swap`."""

    bundle: ModelBundle
    factory: Callable[[], StreamingEstimator]
    forward: torch.nn.Module


@dataclass
class CellState:
    """One cell's estimator and counters."""

    estimator: StreamingEstimator
    seq: int = 0  # estimates published for this cell
    valid: int = 0
    unusable: int = 0  # frames answered invalid for their band or values


@dataclass(frozen=True)
class Outcome:
    """One frame's estimate; ``problem`` says why the frame was unusable ("" if it was used)."""

    cell: str
    estimate: ForceEstimate
    problem: str = ""


class CellEstimators:
    """One estimator state per cell, one forward pass per batch (see the module docstring).

    Not thread-safe: one thread (the batcher's) calls :meth:`estimate` and :meth:`drop`.
    """

    def __init__(self, factory: Callable[[], StreamingEstimator], band: FrameBand, *,
                 bundle: ModelBundle | None = None, min_confidence: float = 0.0, warmup_runs: int = 0) -> None:
        self._factory = factory
        self.band = band
        self.cells: dict[str, CellState] = {}
        self.name = factory().name
        self.forward_passes = 0
        self.batched_frames = 0  # frames that went through the network
        self.bundle = bundle  # the model file in use (hot swap compares the next one with it)
        self.model = bundle.short_hash if bundle is not None else ""  # ForceEstimate.model
        self.min_confidence = float(min_confidence)
        self.warmup_runs = int(warmup_runs)
        self.swaps = 0

    @classmethod
    def from_bundle(cls, kind: str, bundle: ModelBundle, min_confidence: float,
                    warmup_runs: int = 0) -> "CellEstimators":
        return cls(estimator_factory(kind, bundle, min_confidence, warmup_runs), FrameBand.of(bundle),
                   bundle=bundle, min_confidence=min_confidence, warmup_runs=warmup_runs)

    def prepare_swap(self, bundle: ModelBundle) -> PreparedSwap:
        """Check ``bundle`` against the running model and warm its network up (any thread: the
        cells are not touched). Raises :class:`SwapRefused` for another estimator kind, other
        encoder settings (each differing field named), another free-speed encoding or input size."""
        from .core import fused_network
        from .modelfile import settings_differences

        current = self.bundle
        if self.name != "psdregnet" or current is None:
            raise SwapRefused(f"the {self.name} estimator does not swap models (hot swap serves psdregnet)")
        diffs = settings_differences(current.encoder_settings, bundle.encoder_settings)
        if diffs:
            raise SwapRefused("the new model was trained with other encoder settings than the running model's "
                              "(the running encoder's): " + "; ".join(diffs))
        if bundle.free_speed != current.free_speed:
            raise SwapRefused(f"the new model wants frames encoded {_encoding(bundle)}, the running encoder makes "
                              f"them {_encoding(current)}")
        if (bundle.n_bins, bundle.stack_len) != (current.n_bins, current.stack_len):
            raise SwapRefused(f"the new model takes {bundle.n_bins}x{bundle.stack_len} stacks, the running one "
                              f"{current.n_bins}x{current.stack_len}")
        forward = fused_network(bundle)
        x = torch.zeros(1, 1, bundle.n_bins, bundle.stack_len)
        with torch.inference_mode():
            for _ in range(self.warmup_runs):
                forward(x)
        min_conf = self.min_confidence
        return PreparedSwap(bundle, lambda: PsdRegNetEstimator(bundle, warmup_runs=0, min_confidence=min_conf,
                                                               forward=forward), forward)

    def apply_swap(self, prepared: PreparedSwap) -> str:
        """Run the prepared model from the next frame on, every cell keeping its stack (the
        batcher's thread, between two batches: :meth:`FrameBatcher.call`). Returns the previous
        model's short hash."""
        previous = self.model
        for st in self.cells.values():
            st.estimator.use_model(prepared.bundle, prepared.forward)
        self._factory = prepared.factory
        self.bundle = prepared.bundle
        self.model = prepared.bundle.short_hash
        self.swaps += 1
        return previous

    def state(self, cell: str) -> CellState:
        st = self.cells.get(cell)
        if st is None:
            st = self.cells[cell] = CellState(self._factory())
        return st

    def drop(self, cell: str) -> None:
        """Forget a cell (it vanished): a cell of that name starts afresh (stack and seq)."""
        self.cells.pop(cell, None)

    def estimate(self, batch: Sequence[tuple[str, PsdFrame]]) -> list[Outcome]:
        """One outcome per frame, in order; a cell's frames are taken in the order given."""
        outcomes: list[Outcome | None] = [None] * len(batch)
        states = [self.state(cell) for cell, _ in batch]
        problems: list[ValueError | None] = []
        for _, frame in batch:
            try:
                self.band.check(frame)
                problems.append(None)
            except FrameBandMismatch as exc:
                problems.append(exc)
        scores = self._scores(batch, states, problems)
        pending: list[tuple[int, CellState, PsdFrame, Pending]] = []  # frames waiting for the network
        stacks: list[np.ndarray] = []
        for i, ((cell, frame), st) in enumerate(zip(batch, states)):
            try:
                if problems[i] is not None:
                    raise problems[i]
                if i in scores:
                    est = st.estimator.push(frame.psd, frame.gap, frame.tick, scores=scores[i])
                else:
                    est = st.estimator.step(frame.psd, frame.gap, frame.tick)
            except ValueError as exc:  # band, shape or NaN: this frame alone is unusable
                st.estimator.reset()  # the stack must not mix these frames with later ones
                st.unusable += 1
                reason = BAND_REASON if isinstance(exc, FrameBandMismatch) else f"unusable frame: {exc}"
                outcomes[i] = Outcome(cell, self._message(st, frame, Estimate(0.0, False, 0.0, reason)), str(exc))
                continue
            if isinstance(est, Pending):  # copied: a later frame of the same cell moves the stack
                pending.append((i, st, frame, est))
                stacks.append(st.estimator.stack.copy())
            else:
                outcomes[i] = Outcome(cell, self._message(st, frame, est))
        if pending:
            x = torch.from_numpy(np.stack(stacks)).unsqueeze(1)
            with torch.inference_mode():
                z = pending[0][1].estimator.forward_module(x).double().numpy()
            self.forward_passes += 1
            self.batched_frames += len(pending)
            for (i, st, frame, rated), zi in zip(pending, z):
                outcomes[i] = Outcome(batch[i][0], self._message(st, frame, st.estimator.finish(float(zi), rated)))
        return outcomes  # type: ignore[return-value]

    @staticmethod
    def _scores(batch, states, problems) -> dict[int, dict[str, np.ndarray]]:
        """The confidence checks' scores of every usable frame of PSDRegNet cells, computed in
        one vectorised call (each row is what the frame alone gives), by batch index."""
        rows = [i for i, (st, bad) in enumerate(zip(states, problems))
                if bad is None and isinstance(st.estimator, PsdRegNetEstimator) and not batch[i][1].gap]
        if not rows:
            return {}
        s = frame_scores(states[rows[0]].estimator.confidence_rule, np.stack([batch[i][1].psd for i in rows]))
        return {i: {k: v[j : j + 1] for k, v in s.items()} for j, i in enumerate(rows)}

    def _message(self, st: CellState, frame: PsdFrame, est: Estimate) -> ForceEstimate:
        st.seq += 1
        st.valid += int(est.valid)
        return ForceEstimate(seq=st.seq, t=frame.t, tick=frame.tick, force_n=est.force_n,
                             estimator=self.name, valid=est.valid, frame_seq=frame.seq,
                             confidence=min(1.0, max(0.0, float(est.confidence))),
                             confidence_reason=est.reason[:128], model=self.model)


def _encoding(bundle: ModelBundle) -> str:
    fs = bundle.free_speed
    return "plain" if fs is None else f"relative to the free speed (nominal {fs.get('nominal_hz')} Hz)"


@dataclass
class BatchStats:
    """What the batcher did: batches by what closed them, frames, latency from arrival to publish."""

    batches: int = 0
    frames: int = 0
    closed_complete: int = 0  # every expected cell had its frame
    closed_full: int = 0  # max_batch frames
    closed_deadline: int = 0  # the deadline passed first
    late_cells: int = 0  # expected cells a deadline closed a batch without
    latency_s: deque = field(default_factory=lambda: deque(maxlen=100_000))

    def figures(self) -> dict:
        lat = np.asarray(self.latency_s) * 1e3
        pct = {f"latency_p{q}_ms": float(np.percentile(lat, q)) if lat.size else None for q in (50, 99)}
        return {"batches": self.batches, "frames": self.frames, "closed_complete": self.closed_complete,
                "closed_full": self.closed_full, "closed_deadline": self.closed_deadline,
                "late_cells": self.late_cells, "mean_batch": self.frames / self.batches if self.batches else 0.0,
                **pct}


class FrameBatcher:
    """Queue frames of many cells, estimate them in batches, hand each estimate on.

    ``publish(outcome)`` runs on the batcher's thread (:meth:`run`), in arrival order per cell.
    ``clock`` is ``time.monotonic`` by default; :meth:`put` may be called from any thread.
    ``on_failure(items, exc)`` is told of frames whose estimate or publish raised (they are
    dropped; the thread goes on serving every cell); by default it logs.
    """

    def __init__(self, estimators: CellEstimators, publish: Callable[[Outcome], None], *, deadline_s: float,
                 max_batch: int = 64, clock: Callable[[], float] = time.monotonic,
                 on_failure: Callable[[list[tuple[str, PsdFrame]], BaseException], None] | None = None) -> None:
        if deadline_s < 0 or max_batch < 1:
            raise ValueError(f"deadline_s must be >= 0 and max_batch >= 1, got {deadline_s}, {max_batch}")
        self.estimators = estimators
        self.publish = publish
        self.deadline_s = float(deadline_s)
        self.max_batch = int(max_batch)
        self.clock = clock
        self.on_failure = on_failure or self._log_failure
        self.stats = BatchStats()
        self._queue: deque[tuple[str, PsdFrame, float]] = deque()
        self._calls: deque[tuple[Callable[[], object], Future]] = deque()  # run between two batches
        self._expected: set[str] = set()
        self._vanished: set[str] = set()  # state to drop on the batcher's thread
        self._cond = threading.Condition()

    # ------------------------------------------------------------------ any thread

    def put(self, cell: str, frame: PsdFrame) -> None:
        with self._cond:
            self._queue.append((cell, frame, self.clock()))
            self._expected.add(cell)
            self._vanished.discard(cell)
            self._cond.notify()

    def vanish(self, cell: str) -> None:
        """The cell is gone (its liveliness token left, or another estimator serves it now): do
        not wait for it, forget its stack and its frames still queued (they get no estimate)."""
        with self._cond:
            self._queue = deque(item for item in self._queue if item[0] != cell)
            self._expected.discard(cell)
            self._vanished.add(cell)
            self._cond.notify()

    def call(self, fn: Callable[[], object]) -> Future:
        """Run ``fn`` on the batcher's thread between two batches (no frame is estimated while it
        runs, none is dropped for it); the future holds its result or exception."""
        future: Future = Future()
        with self._cond:
            self._calls.append((fn, future))
            self._cond.notify_all()
        return future

    @property
    def expected(self) -> set[str]:
        with self._cond:
            return set(self._expected)

    def wake(self) -> None:
        """Let a waiting :meth:`run_once` return (to check its stop event)."""
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------ the batcher's thread

    def take(self, timeout_s: float | None = None) -> list[tuple[str, PsdFrame, float]]:
        """The next batch (``(cell, frame, arrival)``, arrival order); ``[]`` if none opened in time."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: bool(self._queue or self._calls), timeout_s):
                return []
            if not self._queue:
                return []  # a call arrived: run_once runs it first
            close_at = self._queue[0][2] + self.deadline_s
            while True:
                cells = {c for c, _, _ in self._queue}
                if len(self._queue) >= self.max_batch:
                    self.stats.closed_full += 1
                    break
                if self._expected <= cells:
                    self.stats.closed_complete += 1
                    break
                remaining = close_at - self.clock()
                if remaining <= 0:
                    late = self._expected - cells
                    self._expected -= late  # not waited for again until its next frame
                    self.stats.closed_deadline += 1
                    self.stats.late_cells += len(late)
                    break
                self._cond.wait(remaining)
            n = min(len(self._queue), self.max_batch)
            return [self._queue.popleft() for _ in range(n)]

    def run_once(self, timeout_s: float | None = None) -> int:
        """Take one batch, estimate it and publish each estimate; returns the frames handled."""
        with self._cond:
            gone, self._vanished = self._vanished, set()
            calls, self._calls = self._calls, deque()
        for cell in gone:
            self.estimators.drop(cell)
        for fn, future in calls:
            try:
                future.set_result(fn())
            except Exception as exc:  # the caller gets it; the batcher goes on
                future.set_exception(exc)
        batch = self.take(timeout_s)
        if not batch:
            return 0
        items = [(c, f) for c, f, _ in batch]
        try:
            outcomes = self.estimators.estimate(items)
        except Exception as exc:  # one bad batch must not stop the thread that serves every cell
            for cell in {c for c, _ in items}:
                if (st := self.estimators.cells.get(cell)) is not None:
                    st.estimator.reset()  # its stack may hold part of this batch
            self.on_failure(items, exc)
            outcomes = []
        for outcome, (cell, frame, arrived) in zip(outcomes, batch):
            try:
                self.publish(outcome)
            except Exception as exc:
                self.on_failure([(cell, frame)], exc)
            self.stats.latency_s.append(self.clock() - arrived)
        self.stats.batches += 1
        self.stats.frames += len(batch)
        return len(batch)

    @staticmethod
    def _log_failure(items: list[tuple[str, PsdFrame]], exc: BaseException) -> None:
        logging.getLogger("afrg.estimator").error("dropped %d frame(s) of %s: %r", len(items),
                                                  sorted({c for c, _ in items}), exc)

    def run(self, stop: threading.Event, poll_s: float = 0.2) -> None:
        """:meth:`run_once` until ``stop`` is set."""
        while not stop.is_set():
            self.run_once(poll_s)


class CellAssignment:
    """Which cells one estimator process of a group serves: rendezvous hashing over the live
    members (``members``), so every member computes the same owner for a cell without talking to
    the others, and a member's loss moves only its own cells. ``me = None``: no group, every cell
    is this process's."""

    def __init__(self, me: str | None = None) -> None:
        self.me = me
        self.members: set[str] = {me} if me is not None else set()
        self._owner: dict[str, str] = {}
        self._lock = threading.Lock()  # owns() runs on Zenoh's threads, set_members() on another

    @staticmethod
    def weight(cell: str, member: str) -> int:
        return int.from_bytes(hashlib.blake2b(f"{cell}\0{member}".encode(), digest_size=8).digest(), "big")

    def owner(self, cell: str) -> str | None:
        if self.me is None:
            return None
        with self._lock:
            owner = self._owner.get(cell)
            if owner is None:
                owner = self._owner[cell] = max(sorted(self.members), key=lambda m: self.weight(cell, m))
            return owner

    def owns(self, cell: str) -> bool:
        return self.me is None or self.owner(cell) == self.me

    def set_members(self, members: set[str]) -> None:
        """The live members (this one is always among them)."""
        if self.me is not None:
            with self._lock:
                self.members = set(members) | {self.me}
                self._owner.clear()
