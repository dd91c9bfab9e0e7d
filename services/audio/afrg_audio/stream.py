"""From indexed audio blocks to PSD frames: gaps, warm-up, timestamps and tick rules.

This is the service's core (no Zenoh). A source delivers :class:`AudioBlock` s carrying the
index of their first sample; :class:`PsdStream` feeds a :class:`~afrg_audio.encoder.PsdEncoder`
and turns its frames into :class:`StreamFrame` s with absolute sample indices, times and a gap
flag; :class:`PsdFramer` applies the publishing rule of the clock mode and builds
:class:`~afrg_shared.messages.PsdFrame` messages.

Conventions
    * Sample ``n`` of a block is at time ``block.t + (n - block.start_sample) / fs``
      (``AudioChunk.t`` is the time of the first sample). A frame's ``t`` is the time of the
      last sample of its window, so for a lock-step chunk holding ``(t_{i-1}, t_i]`` it is
      ``t_i``.
    * Frame ends fall on absolute sample indices that are multiples of the hop, so a frame's
      tick on the audio clock is ``end_sample // hop``, and robot_sim's chunks (tick ``i`` holds
      samples ``[(i-1)*hop, i*hop)``) each end exactly on one.
    * Warm-up: the stream starts with zeros in front of its first block, so frames come from
      the first hop on rather than only once a whole window of audio has arrived. Frames whose
      window reaches into those zeros are flagged ``gap``.
    * A block that starts later than the previous one ended means lost samples: up to
      ``max_gap_fill_s`` of them are replaced by zeros (the frame grid keeps its phase) and
      every frame whose window touches them is flagged ``gap``. A longer hole, or a jump
      backwards by more than that, restarts the stream (warm-up again). A block that lies
      wholly before the expected sample by less than that is a late duplicate and is dropped;
      one that overlaps is trimmed to its new samples.
    * Clipping: each frame carries ``clipped_fraction``, the share of its block's samples at full
      scale (``|x| >= CLIP_LEVEL``), so a consumer can tell a saturated input from a loud one (the
      controller's clipping trip, docs/controller.md).
    * A block with ``overflow`` set (the device lost an unknown number of samples just before
      it) flags the frames whose window spans that point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from afrg_shared.messages import PsdFrame

from .encoder import EncoderSettings, PsdEncoder

#: A sample at or beyond this magnitude (full scale is 1.0) counts as clipped.
CLIP_LEVEL = 0.999


def clipped_fraction(samples: np.ndarray) -> float:
    """Share of ``samples`` at full scale (0.0 for an empty block)."""
    x = np.asarray(samples)
    return float(np.count_nonzero(np.abs(x) >= CLIP_LEVEL)) / x.size if x.size else 0.0


@dataclass(frozen=True)
class AudioBlock:
    """Mono samples with the index of the first one in its stream.

    ``t`` is the time of ``samples[0]`` (simulation time in lock-step, monotonic time for live
    input, file time for an unpaced file). ``tick`` is the control tick in lock-step (0 else).
    ``overflow`` says the source lost samples right before this block without knowing how many.
    """

    start_sample: int
    samples: np.ndarray
    sample_rate_hz: int
    t: float
    tick: int = 0
    overflow: bool = False
    source: str = "sim"


class StreamFrame(NamedTuple):
    end_sample: int  # absolute, exclusive: the window is [end_sample - N, end_sample)
    t: float         # time of the window's last sample
    psd: np.ndarray  # float32 (n_bins,) in [0, 1]
    gap: bool        # part of the window was missing (warm-up zeros, lost samples, overflow)


@dataclass
class StreamStats:
    blocks: int = 0
    samples: int = 0
    frames: int = 0
    gap_frames: int = 0
    gaps: int = 0            # holes filled with zeros
    lost_samples: int = 0    # samples in those holes
    overflows: int = 0
    restarts: int = 0
    late_blocks: int = 0
    trimmed_samples: int = 0
    rate_mismatches: int = 0


class PsdStream:
    """Indexed blocks in, absolute frames out (see the module docstring)."""

    def __init__(self, settings: EncoderSettings, *, max_gap_fill_s: float = 1.0,
                 method: str = "auto", encoder=None) -> None:
        self.settings = settings
        # any encoder with PsdEncoder's streaming interface (e.g. free_speed.ReferencedEncoder)
        self.encoder = PsdEncoder(settings, method=method) if encoder is None else encoder
        self._fs = settings.sample_rate_hz
        self._n = settings.window_samples
        self._hop = settings.hop_samples
        self._max_fill = int(round(max_gap_fill_s * self._fs))
        self.stats = StreamStats()
        self._started = False
        self._offset = 0       # absolute sample index = encoder index + offset
        self._next_abs = 0     # absolute index the next block should start at
        self._holes: list[tuple[int, int]] = []  # zero-filled encoder ranges [a, b)
        self._loss_points: list[int] = []        # encoder index p: samples lost between p-1 and p

    @property
    def next_sample(self) -> int:
        """Absolute index the next block is expected to start at."""
        return self._next_abs

    def restart(self) -> None:
        """Forget the stream: the next block starts a new one (warm-up again)."""
        if self._started:
            self.stats.restarts += 1
        self._started = False

    def push(self, block: AudioBlock) -> list[StreamFrame]:
        """Feed one block; return the frames it completes, oldest first."""
        if block.sample_rate_hz != self._fs:
            self.stats.rate_mismatches += 1
            raise ValueError(f"block at {block.sample_rate_hz} Hz, the encoder runs at {self._fs} Hz")
        samples = np.asarray(block.samples)
        if samples.ndim != 1:
            raise ValueError(f"samples must be 1-D mono, got shape {samples.shape}")
        start = int(block.start_sample)
        self.stats.blocks += 1
        frames: list[StreamFrame] = []
        if not self._started:
            if samples.size == 0:  # e.g. robot_sim's tick 0: nothing to anchor the stream on yet
                return []
            self._start(start)
        elif start != self._next_abs:
            behind = self._next_abs - start
            if start > self._next_abs and start - self._next_abs <= self._max_fill:
                missing = start - self._next_abs
                self.stats.gaps += 1
                self.stats.lost_samples += missing
                a = self._next_abs - self._offset
                self._holes.append((a, a + missing))
                frames += self._frames(self.encoder.feed_indexed(np.zeros(missing)), block)
                self._next_abs = start
            elif 0 < behind <= self._max_fill:
                if start + samples.size <= self._next_abs:
                    self.stats.late_blocks += 1
                    return []
                samples = samples[behind:]
                self.stats.trimmed_samples += behind
                start = self._next_abs
            else:
                self.stats.restarts += 1
                self._start(start)
        if block.overflow:
            self.stats.overflows += 1
            self._loss_points.append(start - self._offset)
        self.stats.samples += samples.size
        frames += self._frames(self.encoder.feed_indexed(samples), block)
        self._next_abs = start + samples.size
        return frames

    # ------------------------------------------------------------------ internals

    def _start(self, start: int) -> None:
        # frame ends fall on absolute multiples of the hop (the audio clock's ticks); the first
        # one after the padding is the encoder's first frame, so it holds at least one real sample
        pad = self.settings.first_frame_end_sample - self._hop + start % self._hop
        self.encoder.reset()
        self._holes = [(0, pad)] if pad else []
        self._loss_points = []
        self._offset = start - pad
        self._started = True
        if pad:
            self.encoder.feed_indexed(np.zeros(pad))  # ends before the first frame end: completes none
        self._next_abs = start

    def _frames(self, encoded, block: AudioBlock) -> list[StreamFrame]:
        if not encoded:
            return []
        out = []
        for end, psd in encoded:
            gap = self._touches_loss(end)
            abs_end = end + self._offset
            # the block's clock, extrapolated over filled holes: time of the window's last sample
            out.append(StreamFrame(abs_end, block.t + (abs_end - 1 - block.start_sample) / self._fs, psd, gap))
            self.stats.frames += 1
            self.stats.gap_frames += gap
        # forget losses no later window can reach
        oldest = encoded[-1][0] - self._n + self._hop
        self._holes = [h for h in self._holes if h[1] > oldest]
        self._loss_points = [p for p in self._loss_points if p > oldest]
        return out

    def _touches_loss(self, end: int) -> bool:
        begin = end - self._n
        for a, b in self._holes:
            if a < end and b > begin:
                return True
        for p in self._loss_points:
            if begin < p < end:
                return True
        return False


class PsdFramer:
    """Blocks in, :class:`PsdFrame` messages out, by the clock mode's rule.

    ``lockstep``: exactly one frame per block, with the block's tick: the newest frame the
    block completed, or an all-zero frame flagged ``gap`` if it completed none (an empty or
    short chunk, a wrong sample rate), so the loop never waits for a frame that will not come.
    ``realtime``: every completed frame, with tick = its end sample // hop (the audio clock).
    In lock-step a tick lower than the previous one means the simulator restarted: the stream
    restarts with it, whatever the sample indices say.
    """

    def __init__(self, stream: PsdStream, mode: str) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode = {mode!r} must be 'lockstep' or 'realtime'")
        self.stream = stream
        self.mode = mode
        self.seq = 0
        self.filler_frames = 0
        self.skipped_frames = 0  # lock-step: frames superseded by a newer one of the same block
        self.rejected_blocks = 0
        self.last_problem: str | None = None
        self._last_tick = -1
        s = stream.settings
        self._f_start = float(s.f_start_hz)
        self._df = float(s.df_hz)
        self._zeros = np.zeros(s.n_bins, dtype=np.float32)
        self._fs = s.sample_rate_hz
        self._hop = s.hop_samples

    def process(self, block: AudioBlock) -> list[PsdFrame]:
        """Messages to publish for ``block``; a refused block sets :attr:`last_problem`."""
        self.last_problem = None
        if self.mode == "lockstep":
            if block.tick < self._last_tick:  # the simulator started a new run
                self.stream.restart()
            self._last_tick = block.tick
        try:
            frames = self.stream.push(block)
        except ValueError as exc:
            self.rejected_blocks += 1
            self.last_problem = str(exc)
            frames = []
        clipped = clipped_fraction(block.samples)
        if self.mode == "lockstep":
            if not frames:
                return [self._filler(block, clipped)]
            self.skipped_frames += len(frames) - 1
            f = frames[-1]
            return [self._message(block.tick, f.t, f.psd, f.gap, clipped)]
        return [self._message(f.end_sample // self._hop, f.t, f.psd, f.gap, clipped) for f in frames]

    def _filler(self, block: AudioBlock, clipped: float = 0.0) -> PsdFrame:
        self.filler_frames += 1
        n = int(np.asarray(block.samples).size)
        t = block.t + max(n - 1, 0) / block.sample_rate_hz
        return self._message(block.tick, t, self._zeros, True, clipped)

    def _message(self, tick: int, t: float, psd: np.ndarray, gap: bool, clipped: float = 0.0) -> PsdFrame:
        self.seq += 1
        return PsdFrame(seq=self.seq, t=max(t, 0.0), tick=tick, f_start_hz=self._f_start, df_hz=self._df,
                        psd=psd, gap=bool(gap), clipped_fraction=clipped)
