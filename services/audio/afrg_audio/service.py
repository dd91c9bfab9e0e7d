"""The audio service adapter: a source in, PSD frames (or raw chunks) out over Zenoh.

``encode`` role: blocks from the source go through :class:`~afrg_audio.stream.PsdFramer` and
every resulting :class:`PsdFrame` is published on ``afrg/<cell>/audio/psd``. The simulated
source follows ``time.mode`` (lock-step: one frame per ``AudioChunk`` tick); a file or device
always runs on its own audio clock. ``publish-raw`` role: a file or device's blocks are
published as ``AudioChunk`` on ``afrg/<cell>/audio/raw`` so another host encodes them.
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from afrg_shared.messages import AudioChunk, DiscState, FreeSpeed, JobStatus
from afrg_shared.spectrum import peak_frequency
from afrg_shared.runtime import Service

from .config import AudioServiceConfig
from .sources import AudioSource, AudioSourceError, BlockSink, DeviceSource, FileSource, parse_source
from .free_speed import NOT_FREE_STATES, ReferencedEncoder
from .stream import AudioBlock, PsdFramer

SERVICE_NAME = "audio"


class ZenohChunkSource(AudioSource):
    """``AudioChunk`` messages on ``afrg/<cell>/audio/raw`` (the simulator or a remote mic).

    Payloads that do not decode are dropped and counted by the service runtime.
    """

    name = "sim"

    def __init__(self, service: Service, sample_rate_hz: int) -> None:
        super().__init__(sample_rate_hz)
        self._service = service

    def run(self, on_block: BlockSink, stop: threading.Event) -> None:
        def on_chunk(chunk: AudioChunk) -> None:
            on_block(AudioBlock(start_sample=chunk.start_sample, samples=chunk.samples,
                                sample_rate_hz=chunk.sample_rate_hz, t=chunk.t, tick=chunk.tick,
                                source=chunk.source))

        self._service.subscribe(self._service.keys.audio_raw, AudioChunk, on_chunk)
        while not stop.wait(0.2):  # short waits keep signal handlers responsive
            pass


def open_source(config: AudioServiceConfig, service: Service, *, device_backend=None) -> AudioSource:
    """The source ``audio.source`` names, opened; raises :class:`AudioSourceError`."""
    a = config.audio
    kind, arg = parse_source(a.source)
    block = config.encoder_settings().hop_samples
    if kind == "sim":
        return ZenohChunkSource(service, a.sample_rate_hz)
    if kind == "file":
        return FileSource(arg, sample_rate_hz=a.sample_rate_hz, block_samples=block, channel=a.channel,
                          speed=a.replay_speed, loop=a.replay_loop)
    source = DeviceSource(arg, sample_rate_hz=a.sample_rate_hz, block_samples=block, channel=a.channel,
                          backend=device_backend)
    source.open()
    return source


def encoding_sink(config: AudioServiceConfig, service: Service, mode: str) -> tuple[BlockSink, PsdFramer]:
    """Blocks -> PsdFrames published on audio/psd (and, measuring the tool's free-running
    speed, the reference on tool/free_speed, free while no job state says the tool may touch)."""
    framer = PsdFramer(config.psd_stream(), mode)
    encoder = framer.stream.encoder
    referenced = isinstance(encoder, ReferencedEncoder)
    pub = service.loop_publisher(service.keys.audio_psd)
    lock = threading.Lock()  # the core is single-threaded; Zenoh may call from several threads
    if referenced:
        free_pub = service.publisher(service.keys.tool_free_speed)
        published = [0]

        def on_job_event(event: JobStatus) -> None:
            with lock:
                encoder.free = event.state not in NOT_FREE_STATES

        service.subscribe(service.keys.job_events, JobStatus, on_job_event)
    disc = disc_life_sink(config, service, encoder, lock) if config.audio.disc_life.enabled else None

    def on_block(block: AudioBlock) -> None:
        with lock:
            messages = framer.process(block)
            problem = framer.last_problem
            ref = encoder.reference if referenced else None
            new_ref = ref is not None and encoder.tracker.windows_measured != published[0]
            if new_ref:
                published[0] = encoder.tracker.windows_measured
        if problem:
            service.burst_log.warning("audio:block", f"audio block refused: {problem}")
        for msg in messages:
            pub.put(msg)
        if disc is not None and messages:
            disc(messages, block)
        if new_ref:
            free_pub.put(FreeSpeed(seq=published[0], t=max(block.t, 0.0), hz=ref.hz,
                                   uncertainty_hz=ref.uncertainty_hz, windows=ref.windows,
                                   applied=config.audio.free_speed.correct))

    def stats() -> dict:
        s = framer.stream.stats
        return {**vars(s), "filler_frames": framer.filler_frames, "skipped_frames": framer.skipped_frames,
                "rejected_blocks": framer.rejected_blocks, "encoder_method": framer.stream.encoder.method,
                "mode": mode, **(free_speed_stats(encoder) if referenced else {})}

    service.add_stats("audio", stats)
    return on_block, framer


def disc_life_sink(config: AudioServiceConfig, service: Service, encoder, lock: threading.Lock):
    """The disc-life tracker (:mod:`afrg_audio.disc_life`) on the frames and blocks of the
    encoding sink: DiscState on tool/disc, ``replaced``/``status`` queries on tool/disc/control.

    It runs here, in the audio service, because it needs the raw audio (the wear indicator lies
    in the broadband noise above the PSD band, and the frames are min-max normalised, so their
    level is gone) and the free-speed reference, which this service measures."""
    from .disc_life import DiscLifeTracker, frames_free_speed_hz, load_wear_model

    st = config.audio.disc_life
    wear = load_wear_model(st).material(st.material)
    tracker = DiscLifeTracker(st, wear, config.audio.sample_rate_hz)
    pub = service.publisher(service.keys.tool_disc)
    seq = [0]

    def message(est) -> DiscState:
        seq[0] += 1
        return DiscState(seq=seq[0], t=max(est.t_s, 0.0), tick=est.tick, life_used=est.life_used,
                         sharpness=est.sharpness, mu_predicted=est.mu_predicted, mu_new=est.mu_new,
                         friction_work_j=est.friction_work_j, replace=est.replace, material=est.material,
                         spectral_windows=est.spectral_windows)


    def on_frames(messages, block) -> None:
        out = []
        with lock:
            for i, msg in enumerate(messages):
                peak = peak_frequency(msg.psd, msg.f_start_hz, msg.df_hz) if not msg.gap else None
                samples = block.samples if i == len(messages) - 1 else np.zeros(0)
                est = tracker.step(msg.tick, msg.t, peak, samples, frames_free_speed_hz(encoder))
                if est is not None:
                    out.append(message(est))
        for m in out:
            pub.put(m)

    def on_control(query) -> None:
        what = bytes(query.payload.to_bytes()).decode("utf-8", "replace").strip() if query.payload else "status"
        if what not in ("replaced", "status"):  # refused before it touches the tracker, counted once
            service.count(service.keys.tool_disc_control, "invalid")
            service.burst_log.warning("disc-control", f"refused disc command {what[:64]!r}")
            query.reply_err(f"unknown disc command {what[:64]!r} (replaced | status)".encode())
            return
        with lock:
            if what == "replaced":
                tracker.reset()
                service.log.info("disc replaced: disc-life tracker reset")
            last = tracker.last
            est = tracker.estimate(last.tick if last else 0, last.t_s if last else 0.0)
            tracker.last = est
        msg = message(est)
        query.reply(service.keys.tool_disc_control, msg.encode())
        if what == "replaced":
            pub.put(msg)

    service.queryable(service.keys.tool_disc_control, on_control)
    service.add_stats("disc_life", lambda: {"life_used": tracker.last.life_used if tracker.last else 0.0,
                                            "friction_work_j": tracker.work_j, "spectral_windows": tracker.windows,
                                            "replace": tracker.replace})
    return on_frames


def free_speed_stats(encoder: ReferencedEncoder) -> dict:
    ref = encoder.reference
    return {"free_speed_hz": ref.hz if ref else None, "free_speed_windows": encoder.tracker.windows_measured,
            "free": encoder.free, "bin_frequencies_hz": [round(f, 3) for f in encoder.frequencies_hz[[0, -1]]]}


def raw_sink(service: Service) -> BlockSink:
    """Blocks -> AudioChunks published on audio/raw (remote microphone host)."""
    pub = service.publisher(service.keys.audio_raw)  # a late chunk is a gap, never a stalled mic
    seq = [0]

    def on_block(block: AudioBlock) -> None:
        seq[0] += 1
        pub.put(AudioChunk(seq=seq[0], t=max(block.t, 0.0), tick=block.tick, sample_rate_hz=block.sample_rate_hz,
                           start_sample=block.start_sample, samples=block.samples, source=block.source))

    service.add_stats("audio", lambda: {"raw_chunks": seq[0]})
    return on_block


def main(config: AudioServiceConfig, *, device_backend=None,
         on_ready: Callable[[Service], None] | None = None) -> int:
    """Run the audio service until stopped (or until a non-looping file ends). Exit code."""
    with Service(SERVICE_NAME, config) as svc:
        try:
            source = open_source(config, svc, device_backend=device_backend)
        except AudioSourceError as exc:
            svc.log.error("%s", exc)
            return 1
        with source:
            if config.audio.role == "publish-raw":
                sink = raw_sink(svc)
                what = f"publishing raw audio on {svc.keys.audio_raw}"
            else:
                mode = config.time.mode if source.name == "sim" else "realtime"
                sink, framer = encoding_sink(config, svc, mode)
                what = (f"encoding ({mode}, {framer.stream.encoder.method} kernel) to {svc.keys.audio_psd}")
            svc.log.info("source %s: %s", config.audio.source, what)
            if on_ready is not None:
                on_ready(svc)
            try:
                source.run(sink, svc.stop_event)
            except AudioSourceError as exc:
                svc.log.error("%s", exc)
                return 1
            if not svc.stop_event.is_set():
                svc.log.info("source %s ended", config.audio.source)
    return 0
