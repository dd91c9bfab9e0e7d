"""Configuration of the audio service (``[audio]`` section of a cell config)."""

from __future__ import annotations

from dataclasses import dataclass

from afrg_shared.config import ConfigError, RuntimeSettings, section, setting

from .disc_life import DiscLifeSettings
from .encoder import EncoderConfigError, EncoderSettings
from .free_speed import FreeSpeedSettings, ReferencedEncoder
from .stream import PsdStream
from .sources import parse_source

ROLES = ("encode", "publish-raw")


@dataclass(frozen=True)
class AudioSettings:
    """The audio section. The encoder's control rate is ``time.control_rate_hz``."""

    source: str = setting("sim", help="sim | file:PATH | device | device:NAME (index or part of the name)")
    role: str = setting("encode", choices=ROLES,
                        help="encode: publish PSD frames; publish-raw: publish the device/file audio as "
                             "AudioChunks on audio/raw (remote microphone host) for an encoder elsewhere")
    sample_rate_hz: int = setting(96000, lo=1000, hi=1_000_000)
    window_s: float = setting(0.1, lo=1e-4, hi=10.0, help="STFT window t_ws; df = 1/window_s")
    f_start_hz: float = setting(250.0, lo=0.0, hi=500_000.0, help="centre of the first kept bin")
    n_bins: int = setting(35, lo=2, hi=65536)
    channel: int = setting(0, lo=0, hi=255, help="input channel of a file or device")
    replay_speed: float = setting(1.0, lo=0.0, hi=1000.0, help="file source: 1 = real time, 0 = as fast as possible")
    replay_loop: bool = setting(False, help="file source: start again at the end")
    max_gap_fill_s: float = setting(1.0, lo=0.0, hi=60.0,
                                    help="lost audio up to this long is zero-filled (frames flagged gap); "
                                         "longer holes restart the stream")
    free_speed: FreeSpeedSettings = section(FreeSpeedSettings)
    disc_life: DiscLifeSettings = section(DiscLifeSettings)


@dataclass(frozen=True)
class AudioServiceConfig(RuntimeSettings):
    audio: AudioSettings = section(AudioSettings)

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            kind, _ = parse_source(self.audio.source)
        except ValueError as exc:
            raise ConfigError(f"audio.source = {exc}") from None
        if self.audio.role == "publish-raw" and kind == "sim":
            raise ConfigError("audio.role = 'publish-raw' needs a file or device source "
                              "(audio.source = 'sim' would republish the simulator's own audio)")
        self.encoder_settings()  # validates the combination at start

    def psd_stream(self) -> PsdStream:
        """The PSD stream this config describes (the service's and the in-process cell's)."""
        settings = self.encoder_settings()
        fs = self.audio.free_speed
        encoder = ReferencedEncoder(settings, fs) if fs.measure else None
        return PsdStream(settings, max_gap_fill_s=self.audio.max_gap_fill_s, encoder=encoder)

    def encoder_settings(self) -> EncoderSettings:
        """The encoder this config describes; errors name the config field."""
        a = self.audio
        try:
            return EncoderSettings(sample_rate_hz=a.sample_rate_hz, window_s=a.window_s,
                                   control_rate_hz=self.time.control_rate_hz, f_start_hz=a.f_start_hz,
                                   n_bins=a.n_bins)
        except EncoderConfigError as exc:
            path = "time.control_rate_hz" if exc.field == "control_rate_hz" else f"audio.{exc.field}"
            raise exc.with_path(path) from None
