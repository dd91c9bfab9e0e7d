"""The audio service as a separate process over real Zenoh on loopback."""

from __future__ import annotations

import queue
import time

import msgpack
import numpy as np
import pytest
import soundfile

from afrg_audio.config import AudioServiceConfig
from afrg_audio.service import main as service_main
from afrg_shared.config import ZenohSettings, load_config
from afrg_shared.keys import CellKeys
from afrg_shared.messages import AudioChunk, PsdFrame
from afrg_shared.procs import afrg_argv
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

FS = 96_000
HOP = 960
CELL = "audiotest"


def tone_chunk(tick: int, x: np.ndarray) -> AudioChunk:
    """robot_sim's chunk of tick ``tick``: samples [(tick-1)*hop, tick*hop), t of the first one."""
    if tick == 0:
        return AudioChunk(seq=0, t=0.0, tick=0, sample_rate_hz=FS, start_sample=0,
                          samples=np.zeros(0, np.float32))
    s0 = (tick - 1) * HOP
    return AudioChunk(seq=tick, t=s0 / FS, tick=tick, sample_rate_hz=FS, start_sample=s0, samples=x[s0:s0 + HOP])


class Peer:
    """The test's side of the network: publish raw audio, collect PSD frames."""

    def __init__(self, endpoint: str, key: str, msg_type) -> None:
        self.keys = CellKeys(CELL)
        self.session = open_session(ZenohSettings(connect=[endpoint]))
        self.received: queue.Queue = queue.Queue()
        self._sub = self.session.declare_subscriber(
            key, lambda sample: self.received.put(msg_type.decode(sample.payload.to_bytes())))
        self.raw = self.session.declare_publisher(self.keys.audio_raw)

    def next(self, timeout_s: float = 5.0):
        return self.received.get(timeout=timeout_s)

    def close(self) -> None:
        self._sub.undeclare()
        self.raw.undeclare()
        self.session.close()


def wait_until_serving(peer: Peer, timeout_s: float = 30.0) -> None:
    """Send robot_sim's tick 0 (empty chunk) until the service answers it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        peer.raw.put(tone_chunk(0, np.zeros(0, np.float32)).encode())
        try:
            frame = peer.next(0.2)
        except queue.Empty:
            continue
        assert frame.tick == 0 and frame.gap
        while not peer.received.empty():  # answers to earlier probes
            assert peer.received.get().tick == 0
        return
    raise AssertionError("the audio service did not answer within the timeout")


def test_lockstep_service_answers_every_tick_flags_gaps_and_survives_bad_payloads(endpoint, processes):
    proc = processes.start("audio", afrg_argv("audio", "--listen", endpoint, "--cell", CELL, "--source", "sim"))
    peer = Peer(endpoint, CellKeys(CELL).audio_psd, PsdFrame)
    try:
        wait_until_serving(peer)
        t = np.arange(60 * HOP) / FS
        x = (0.4 * np.sin(2 * np.pi * 470.0 * t)).astype(np.float32)
        frames = {}
        lost = 30
        for tick in range(1, 45):
            if tick == lost:
                continue
            peer.raw.put(tone_chunk(tick, x).encode())
            frame = peer.next()
            frames[frame.tick] = frame
            assert frame.tick == tick  # lock-step: the answer to this chunk, nothing else
        assert frame.t == pytest.approx((44 * HOP - 1) / FS)
        assert all(frames[k].gap for k in range(1, 10))  # warm-up: less than a window of audio
        assert not any(frames[k].gap for k in range(10, lost))
        assert all(frames[k].gap for k in range(lost + 1, lost + 10))  # windows over the lost chunk
        assert not any(frames[k].gap for k in range(lost + 10, 45))
        assert all(int(frames[k].psd.argmax()) == 22 for k in range(10, lost))  # 470 Hz

        # malformed payloads are counted, not fatal
        nan_chunk = tone_chunk(45, x).to_dict()
        nan_chunk["samples"]["data"] = np.full(HOP, np.nan, np.float32).tobytes()
        for payload in (b"\x93not msgpack", msgpack.packb(nan_chunk, use_bin_type=True),
                        frames[12].encode()):  # the wrong kind on audio/raw
            peer.raw.put(payload)
        peer.raw.put(tone_chunk(45, x).encode())
        assert peer.next().tick == 45 and proc.alive()

        stats = query_stats(peer.session, peer.keys, "audio")
        assert stats["keys"][peer.keys.audio_raw]["invalid"] == 3
        assert stats["audio"]["gaps"] == 1 and stats["audio"]["lost_samples"] == HOP
        assert stats["audio"]["encoder_method"] == "blocks" and stats["audio"]["mode"] == "lockstep"
    finally:
        peer.close()
    assert proc.stop() == 0  # SIGTERM is a clean shutdown
    assert "stopped" in proc.output()


def test_remote_microphone_host_publishes_raw_chunks_from_its_source(endpoint, processes, tmp_path):
    path = tmp_path / "mic.wav"
    soundfile.write(path, (0.3 * np.sin(2 * np.pi * 300.0 * np.arange(FS // 5) / FS)).astype(np.float32), FS)
    proc = processes.start("mic", afrg_argv("audio", "--listen", endpoint, "--cell", CELL, "--source",
                                            f"file:{path}", "--publish-raw", "--set", "audio.replay_loop=true"))
    peer = Peer(endpoint, CellKeys(CELL).audio_raw, AudioChunk)
    try:
        chunks = [peer.next(30.0)]
        chunks += [peer.next() for _ in range(30)]
    finally:
        peer.close()
    starts = [c.start_sample for c in chunks]
    assert np.all(np.diff(starts) == HOP)  # consecutive, no gaps, across the loop point too
    assert all(c.sample_rate_hz == FS and c.source == "file" and c.samples.size == HOP for c in chunks)
    dt = np.diff([c.t for c in chunks])
    assert np.allclose(dt, HOP / FS)  # real-time pacing: audio clock timestamps
    assert proc.stop() == 0


def test_service_without_a_device_exits_with_a_clear_error(caplog):
    class NoDevices:
        PortAudioError = RuntimeError

        def query_devices(self, device=None, kind=None):
            if kind is None:
                return []
            raise RuntimeError("Error querying device -1")

    cfg = load_config(AudioServiceConfig, overrides=['audio.source="device"', f'cell="{CELL}"'], env={})
    with caplog.at_level("ERROR"):
        assert service_main(cfg, device_backend=NoDevices()) == 1
    assert "no default audio input device" in caplog.text


def test_the_service_measures_the_free_speed_in_the_air_and_encodes_relative_to_it(endpoint, processes):
    """Free-running audio (no job) gives tool/free_speed; once a job event says the tool may
    touch the work, the reference holds and the loaded tone is encoded relative to it."""
    from afrg_audio.free_speed import FreeSpeedSettings, referenced_frequencies
    from afrg_audio.encoder import EncoderSettings
    from afrg_shared.messages import FreeSpeed, JobStatus

    proc = processes.start("audio", afrg_argv("audio", "--listen", endpoint, "--cell", CELL, "--source", "sim",
                                              "--set", "audio.free_speed.measure=true",
                                              "--set", "audio.free_speed.correct=true"))
    peer = Peer(endpoint, CellKeys(CELL).audio_psd, PsdFrame)
    references: queue.Queue = queue.Queue()
    sub = peer.session.declare_subscriber(peer.keys.tool_free_speed,
                                          lambda s: references.put(FreeSpeed.decode(s.payload.to_bytes())))
    events = peer.session.declare_publisher(peer.keys.job_events)
    try:
        wait_until_serving(peer)
        free_hz, loaded_hz = 550.0, 420.0
        n = 120 * HOP
        t = np.arange(n) / FS
        f = np.where(np.arange(n) < 60 * HOP, free_hz, loaded_hz)
        phase = 2 * np.pi * np.cumsum(f) / FS
        x = (0.3 * np.sin(phase) + 0.15 * np.sin(2 * phase) + 0.1 * np.sin(3 * phase)
             + 0.002 * np.random.default_rng(0).standard_normal(t.size)).astype(np.float32)
        for tick in range(1, 61):
            peer.raw.put(tone_chunk(tick, x).encode())
            assert peer.next().tick == tick
        first = references.get(timeout=10.0)
        assert first.hz == pytest.approx(free_hz, abs=0.5) and first.applied
        events.put(JobStatus(seq=1, t=0.6, job_id="j", state="grind").encode())
        deadline = time.monotonic() + 10.0
        while query_stats(peer.session, peer.keys, "audio")["audio"]["free"]:
            assert time.monotonic() < deadline, "the job event did not reach the audio service"
        while not references.empty():
            references.get()
        windows = query_stats(peer.session, peer.keys, "audio")["audio"]["free_speed_windows"]
        for tick in range(61, 121):
            peer.raw.put(tone_chunk(tick, x).encode())
            frame = peer.next()
        stats = query_stats(peer.session, peer.keys, "audio")["audio"]
        assert stats["free_speed_windows"] == windows and references.empty()  # not measured in contact
        bins = referenced_frequencies(EncoderSettings().bin_frequencies_hz, stats["free_speed_hz"],
                                      FreeSpeedSettings())
        assert bins[int(frame.psd.argmax())] == pytest.approx(loaded_hz, abs=10.0)
        assert bins[0] == pytest.approx(stats["bin_frequencies_hz"][0], abs=0.3)  # retuned within 0.25 Hz
    finally:
        sub.undeclare()
        events.undeclare()
        peer.close()
    assert proc.stop() == 0


def test_the_disc_life_tracker_publishes_the_disc_state_and_afrg_disc_replaced_resets_it(endpoint, processes, capsys):
    """audio.disc_life.enabled: a loaded tone (420 Hz against a 550 Hz free speed) does friction
    work, published on tool/disc; ``afrg disc replaced`` resets the tracker and is answered."""
    from afrg_shared.messages import DiscState
    from afrg_stack.disc import main as disc_main

    proc = processes.start("audio", afrg_argv("audio", "--listen", endpoint, "--cell", CELL, "--source", "sim",
                                              "--set", "audio.disc_life.enabled=true",
                                              "--set", "audio.disc_life.free_speed_hz=550.0",
                                              "--set", "audio.disc_life.publish_period_s=0.0"))
    peer = Peer(endpoint, CellKeys(CELL).audio_psd, PsdFrame)
    states: queue.Queue = queue.Queue()
    sub = peer.session.declare_subscriber(peer.keys.tool_disc,
                                          lambda s: states.put(DiscState.decode(s.payload.to_bytes())))
    try:
        wait_until_serving(peer)
        n = 80 * HOP
        phase = 2 * np.pi * 420.0 * np.arange(n) / FS
        x = (0.3 * np.sin(phase) + 0.05 * np.random.default_rng(1).standard_normal(n)).astype(np.float32)
        for tick in range(1, 81):
            peer.raw.put(tone_chunk(tick, x).encode())
            assert peer.next().tick == tick
        last = None
        while last is None or last.tick < 80:
            last = states.get(timeout=10.0)
        # 30 % below the free speed: the shipped sus304 model's load torque times the speed, per period
        assert last.friction_work_j > 0 and last.material == "sus304" and not last.replace
        assert 0 < last.life_used < 1 and last.mu_predicted < last.mu_new
        assert disc_main(["status", "--connect", endpoint, "--cell", CELL]) == 0
        assert f"friction work {last.friction_work_j:.0f} J" in capsys.readouterr().out
        # an unknown command: an error reply, counted invalid once, the tracker untouched
        replies = list(peer.session.get(peer.keys.tool_disc_control, payload=b"explode", timeout=10.0))
        assert len(replies) == 1 and replies[0].err is not None
        assert b"unknown disc command" in replies[0].err.payload.to_bytes()
        counters = query_stats(peer.session, peer.keys, "audio")["keys"][peer.keys.tool_disc_control]
        assert counters["invalid"] == 1 and counters["received"] == 2  # status, then this
        assert disc_main(["status", "--connect", endpoint, "--cell", CELL]) == 0
        assert f"friction work {last.friction_work_j:.0f} J" in capsys.readouterr().out
        assert disc_main(["replaced", "--connect", endpoint, "--cell", CELL]) == 0
        assert "friction work 0 J" in capsys.readouterr().out
        reset = states.get(timeout=10.0)
        while reset.friction_work_j > 0:  # states of the ticks before the reset
            reset = states.get(timeout=10.0)
        assert reset.life_used == 0.0 and reset.sharpness == 1.0
        assert query_stats(peer.session, peer.keys, "audio")["disc_life"]["friction_work_j"] == 0.0
    finally:
        sub.undeclare()
        peer.close()
    assert proc.stop() == 0
