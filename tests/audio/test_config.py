"""Service configuration: defaults, overrides and errors that name the field."""

from __future__ import annotations

import pytest

from afrg_audio.config import AudioServiceConfig
from afrg_audio.encoder import EncoderSettings
from afrg_shared.cli import main as afrg_main
from afrg_shared.config import ConfigError, load_config


def load(*overrides: str) -> AudioServiceConfig:
    return load_config(AudioServiceConfig, overrides=list(overrides), env={})


def test_defaults_describe_the_papers_encoder():
    cfg = load()
    assert cfg.audio.source == "sim" and cfg.audio.role == "encode"
    assert cfg.encoder_settings() == EncoderSettings()


def test_the_encoder_follows_the_cell_control_rate():
    cfg = load("time.control_rate_hz=500", "audio.window_s=0.05", "audio.f_start_hz=200")
    s = cfg.encoder_settings()
    assert (s.control_rate_hz, s.hop_samples, s.window_samples, s.df_hz) == (500.0, 192, 4800, 20.0)


@pytest.mark.parametrize("override, message", [
    ("audio.window_s=0.005", r"^audio\.window_s = 0\.005 is shorter than one control period"),
    ("time.control_rate_hz=7", r"^time\.control_rate_hz = 7\.0 gives a hop of"),
    ("audio.f_start_hz=255", r"^audio\.f_start_hz = 255\.0 is not a multiple of the bin width"),
    ("audio.n_bins=5000", r"^audio\.n_bins = 5000 .*beyond the Nyquist"),
    ("audio.n_bins=1", r"^audio\.n_bins = 1 is out of range"),
    ("audio.sample_rate_hz=500", r"^audio\.sample_rate_hz = 500 is out of range"),
    ("audio.role=\"shout\"", r"^audio\.role = 'shout' is not one of"),
    ("audio.source=\"mic\"", r"^audio\.source = 'mic' must be sim, file:PATH, device or device:NAME"),
    ("audio.windw_s=0.1", r"unknown setting audio\.windw_s"),
])
def test_bad_settings_fail_at_start_naming_the_field(override, message):
    with pytest.raises(ConfigError, match=message):
        load(override)


def test_publishing_raw_audio_needs_a_real_source():
    with pytest.raises(ConfigError, match="publish-raw.*file or device"):
        load('audio.role="publish-raw"')
    assert load('audio.role="publish-raw"', 'audio.source="device:USB"').audio.role == "publish-raw"


def test_cli_reports_a_bad_setting_and_exits_2(capsys):
    assert afrg_main(["audio", "--set", "audio.window_s=0.005"]) == 2
    assert "audio.window_s = 0.005" in capsys.readouterr().err
    assert afrg_main(["audio", "--source", "nonsense"]) == 2
    assert "audio.source = 'nonsense'" in capsys.readouterr().err
