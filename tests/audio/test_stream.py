"""Blocks to frames: warm-up, gaps, restarts, timestamps and the lock-step/real-time rules."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_audio.encoder import EncoderSettings, PsdEncoder
from afrg_audio.stream import AudioBlock, PsdFramer, PsdStream

FS = 96_000


def signal(seconds: float, freq_hz: float = 400.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * FS)) / FS
    return (0.4 * np.sin(2 * np.pi * freq_hz * t) + 0.02 * rng.standard_normal(t.size)).astype(np.float32)


def robot_sim_blocks(x: np.ndarray, hop: int, skip: set[int] = frozenset()):
    """Chunks the way robot_sim sends them: tick 0 empty, tick i holds [(i-1)*hop, i*hop)."""
    yield AudioBlock(start_sample=0, samples=np.zeros(0, np.float32), sample_rate_hz=FS, t=0.0, tick=0)
    for i in range(1, x.size // hop + 1):
        s0 = (i - 1) * hop
        if i not in skip:
            yield AudioBlock(start_sample=s0, samples=x[s0:s0 + hop], sample_rate_hz=FS, t=s0 / FS, tick=i)


def test_lockstep_gives_one_frame_per_chunk_with_its_tick_and_end_time():
    s = EncoderSettings()
    hop, n = s.hop_samples, s.window_samples
    framer = PsdFramer(PsdStream(s), "lockstep")
    x = signal(0.5)
    frames = [(b, framer.process(b)) for b in robot_sim_blocks(x, hop)]
    assert all(len(msgs) == 1 for _, msgs in frames)
    msgs = [m[0] for _, m in frames]
    assert [m.tick for m in msgs] == list(range(len(msgs)))
    # tick 0 (no audio yet) is a zero frame flagged gap; warm-up frames overlap the zero padding
    assert msgs[0].gap and not msgs[0].psd.any()
    warm = n // hop  # ticks 1..warm-1 have less than a full window of real audio
    assert all(m.gap for m in msgs[1:warm]) and not any(m.gap for m in msgs[warm:])
    # every frame ends at its chunk's last sample; once full it equals the batch encoding
    for block, (m,) in frames[1:]:
        assert m.t == pytest.approx((block.start_sample + hop - 1) / FS, abs=1e-12)
    batch = PsdEncoder(s).encode_signal(x)
    assert np.array_equal(np.stack([m.psd for m in msgs[warm:]]), batch)
    assert (m.f_start_hz, m.df_hz) == (250.0, 10.0)
    assert framer.filler_frames == 1 and framer.skipped_frames == 0


def test_a_skipped_chunk_is_zero_filled_and_flags_exactly_the_frames_it_touches():
    s = EncoderSettings()
    hop, n = s.hop_samples, s.window_samples
    framer = PsdFramer(PsdStream(s), "lockstep")
    lost_tick = 20
    msgs = {}
    for b in robot_sim_blocks(signal(0.6), hop, skip={lost_tick}):
        (m,) = framer.process(b)
        msgs[m.tick] = m
    assert lost_tick not in msgs
    flagged = {t for t, m in msgs.items() if m.gap and t >= n // hop}
    # the lost samples [(19)*hop, 20*hop) lie in the windows of ticks 21..29
    assert flagged == set(range(lost_tick + 1, lost_tick + n // hop))
    stats = framer.stream.stats
    assert (stats.gaps, stats.lost_samples) == (1, hop)


def test_realtime_publishes_every_frame_with_audio_clock_ticks():
    s = EncoderSettings(control_rate_hz=500.0)
    hop = s.hop_samples
    framer = PsdFramer(PsdStream(s), "realtime")
    x = signal(0.3)
    out = []
    pos = 0
    for size in (100, 5000, 1, 3000, 50_000, 10_000):  # chunks that do not follow the hop
        out += framer.process(AudioBlock(start_sample=pos, samples=x[pos:pos + size], sample_rate_hz=FS,
                                         t=10.0 + pos / FS))
        pos += size
    ticks = [m.tick for m in out]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))
    assert [m.seq for m in out] == list(range(1, len(out) + 1))
    for m in out:
        assert m.t == pytest.approx(10.0 + (m.tick * hop - 1) / FS, abs=1e-9)


def test_late_duplicate_is_dropped_and_overlap_trimmed():
    s = EncoderSettings()
    hop = s.hop_samples
    stream = PsdStream(s)
    x = signal(0.3)
    stream.push(AudioBlock(start_sample=0, samples=x[:5 * hop], sample_rate_hz=FS, t=0.0))
    assert stream.push(AudioBlock(start_sample=hop, samples=x[hop:2 * hop], sample_rate_hz=FS, t=0.0)) == []
    assert stream.stats.late_blocks == 1
    # overlapping block: only its new half is used, the grid stays in phase
    frames = stream.push(AudioBlock(start_sample=4 * hop + hop // 2, samples=x[4 * hop + hop // 2:6 * hop],
                                    sample_rate_hz=FS, t=(4 * hop + hop // 2) / FS))
    assert stream.stats.trimmed_samples == hop // 2
    assert [f.end_sample for f in frames] == [6 * hop]
    assert stream.next_sample == 6 * hop


def test_a_long_hole_or_a_jump_back_restarts_the_stream():
    s = EncoderSettings()
    hop = s.hop_samples
    stream = PsdStream(s, max_gap_fill_s=0.5)
    x = signal(0.2)
    stream.push(AudioBlock(start_sample=0, samples=x[:hop], sample_rate_hz=FS, t=0.0))
    far = 10 * FS
    (f,) = stream.push(AudioBlock(start_sample=far, samples=x[:hop], sample_rate_hz=FS, t=far / FS))
    assert stream.stats.restarts == 1 and f.gap and f.end_sample == far + hop
    (g,) = stream.push(AudioBlock(start_sample=0, samples=x[:hop], sample_rate_hz=FS, t=0.0))
    assert stream.stats.restarts == 2 and g.end_sample == hop


def test_overflow_flags_frames_spanning_the_loss_point():
    s = EncoderSettings()
    hop, n = s.hop_samples, s.window_samples
    stream = PsdStream(s)
    x = signal(0.5)
    flags = []
    for i in range(40):
        blk = AudioBlock(start_sample=i * hop, samples=x[i * hop:(i + 1) * hop], sample_rate_hz=FS,
                         t=i * hop / FS, overflow=(i == 20))
        flags += [(f.end_sample // hop, f.gap) for f in stream.push(blk)]
    flagged = sorted(t for t, gap in flags if gap and t >= n // hop)
    # loss between sample 20*hop-1 and 20*hop: windows ending at ticks 21..29 span it
    assert flagged == list(range(21, 21 + n // hop - 1))
    assert stream.stats.overflows == 1


def test_wrong_rate_block_gives_a_gap_filler_in_lockstep_and_nothing_in_realtime():
    s = EncoderSettings()
    bad = AudioBlock(start_sample=0, samples=np.zeros(480, np.float32), sample_rate_hz=48_000, t=1.0, tick=7)
    lock = PsdFramer(PsdStream(s), "lockstep")
    (m,) = lock.process(bad)
    assert m.tick == 7 and m.gap and not m.psd.any()
    assert "48000 Hz" in lock.last_problem and lock.rejected_blocks == 1
    real = PsdFramer(PsdStream(s), "realtime")
    assert real.process(bad) == [] and real.rejected_blocks == 1


def test_framer_rejects_an_unknown_mode():
    with pytest.raises(ValueError, match="mode"):
        PsdFramer(PsdStream(EncoderSettings()), "sometimes")


def test_a_restarted_simulation_restarts_the_stream_in_lockstep():
    s = EncoderSettings()
    framer = PsdFramer(PsdStream(s), "lockstep")
    x = signal(0.3)
    first = [framer.process(b)[0] for b in robot_sim_blocks(x[:20 * s.hop_samples], s.hop_samples)]
    again = [framer.process(b)[0] for b in robot_sim_blocks(x, s.hop_samples)]
    assert [m.tick for m in again] == list(range(len(again)))
    assert framer.stream.stats.restarts == 1 and framer.stream.stats.late_blocks == 0
    # the second run encodes exactly like the first: same warm-up, same frames
    assert all(np.array_equal(a.psd, b.psd) and a.gap == b.gap for a, b in zip(first, again))
    assert not again[-1].gap
