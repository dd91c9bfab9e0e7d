"""The PSD encoder core: spectrum, band, normalisation, streaming, frame grid, settings."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from hypothesis import HealthCheck, given, settings as hyp_settings, strategies as st

from afrg_audio.encoder import (CONSTANT_RANGE_PSD, EncoderConfigError, EncoderSettings, PsdEncoder,
                                psd_density)
from afrg_shared.config import ConfigError

FS = 96_000
METHODS = ("blocks", "fft")


def tone(freq_hz: float, seconds: float, *, fs: int = FS, amplitude: float = 0.5, noise: float = 0.01,
         seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * fs))) / fs
    x = amplitude * np.sin(2 * np.pi * freq_hz * t + 0.3) + noise * rng.standard_normal(t.size)
    return x.astype(np.float32)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("freq_hz", [260.0, 333.0, 400.0, 517.0, 580.0])
def test_a_tone_peaks_in_the_bin_of_its_frequency(method, freq_hz):
    s = EncoderSettings()
    frames = PsdEncoder(s, method=method).encode_signal(tone(freq_hz, 0.5))
    expected_bin = int(round((freq_hz - s.f_start_hz) / s.df_hz))
    assert frames.shape == (s.frame_count(FS // 2), s.n_bins)
    assert (frames.argmax(axis=1) == expected_bin).all()
    assert np.allclose(frames[:, expected_bin], 1.0)


@pytest.mark.parametrize("rate_hz", [125.0, 500.0])
def test_a_tone_peaks_in_the_right_bin_at_other_control_rates(rate_hz):
    s = EncoderSettings(control_rate_hz=rate_hz)
    frames = PsdEncoder(s).encode_signal(tone(440.0, 0.4))
    assert len(frames) == s.frame_count(int(0.4 * FS))
    assert (s.bin_frequencies_hz[frames.argmax(axis=1)] == 440.0).all()


def test_default_band_is_35_bins_of_10_hz_from_250_hz():
    s = EncoderSettings()
    f = s.bin_frequencies_hz
    assert (s.window_samples, s.hop_samples, s.df_hz) == (9600, 960, 10.0)
    assert f.size == 35 and f[0] == 250.0 and f[-1] == 590.0
    assert np.allclose(np.diff(f), 10.0)


@pytest.mark.parametrize("method", METHODS)
def test_band_edges_are_the_first_and_last_bins(method):
    s = EncoderSettings()
    enc = PsdEncoder(s, method=method)
    assert (enc.encode_signal(tone(250.0, 0.3)).argmax(axis=1) == 0).all()
    assert (enc.encode_signal(tone(590.0, 0.3)).argmax(axis=1) == s.n_bins - 1).all()
    # one bin outside the band only the Hann main lobe's flank reaches the edge bin, and the
    # periodic Hann window leaves nothing two bins away
    below = enc.encode_signal(tone(240.0, 0.3, noise=0.0))[0]
    above = enc.encode_signal(tone(600.0, 0.3, noise=0.0))[0]
    assert below[0] == 1.0 and below[1:].max() < 1e-6
    assert above[-1] == 1.0 and above[:-1].max() < 1e-6


def test_band_may_reach_nyquist_but_not_beyond():
    fs = 8000
    ok = EncoderSettings(sample_rate_hz=fs, window_s=0.1, control_rate_hz=100, f_start_hz=3660.0, n_bins=35)
    assert ok.bin_frequencies_hz[-1] == fs / 2
    x = tone(3900.0, 0.3, fs=fs)
    assert (PsdEncoder(ok, method="blocks").encode_signal(x).argmax(axis=1) == 24).all()
    with pytest.raises(EncoderConfigError, match="n_bins") as err:
        EncoderSettings(sample_rate_hz=fs, window_s=0.1, control_rate_hz=100, f_start_hz=3670.0, n_bins=35)
    assert err.value.field == "n_bins" and "Nyquist" in str(err.value)


@pytest.mark.parametrize("method", METHODS)
def test_band_including_dc_matches_the_periodogram(method):
    s = EncoderSettings(f_start_hz=0.0, n_bins=40)
    x = tone(120.0, 0.1, noise=0.2)[:s.window_samples].astype(np.float64) + 0.1
    enc = PsdEncoder(s, method=method)
    got = enc.encode_signal(x)[0]
    _, ref = scipy.signal.periodogram(x, FS, window="hann", scaling="density", detrend=False)
    ref = ref[:40]
    assert np.allclose(got, (ref - ref.min()) / (ref.max() - ref.min()), atol=1e-6)


def test_psd_scaling_is_the_one_sided_hann_periodogram_density():
    s = EncoderSettings()
    x = tone(400.0, 0.1, noise=0.1).astype(np.float64)
    _, ref = scipy.signal.periodogram(x, FS, window="hann", scaling="density", detrend=False)
    band = slice(s.first_bin, s.first_bin + s.n_bins)
    assert np.allclose(psd_density(x, s), ref[band], rtol=1e-9)
    # Parseval-style sanity of the unit: a 0.5 amplitude tone has power 0.125 spread over the
    # Hann main lobe (equivalent noise bandwidth 1.5 bins)
    assert np.isclose(psd_density(x, s).sum() * s.df_hz, 0.125, rtol=0.02)


@pytest.mark.parametrize("method", METHODS)
def test_blocks_and_fft_kernels_agree(method):
    s = EncoderSettings(control_rate_hz=125.0)
    x = tone(300.0, 0.5, noise=0.3, seed=4)
    a = PsdEncoder(s, method="blocks").encode_signal(x)
    b = PsdEncoder(s, method="fft").encode_signal(x)
    assert a.shape == b.shape
    assert np.abs(a - b).max() < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_frames_are_float32_in_unit_range_with_exact_extremes(method):
    s = EncoderSettings()
    rng = np.random.default_rng(1)
    x = (rng.standard_normal(FS) * 0.3).clip(-1, 1).astype(np.float32)
    frames = PsdEncoder(s, method=method).encode_signal(x)
    assert frames.dtype == np.float32
    assert frames.min() >= 0.0 and frames.max() <= 1.0
    assert (frames.min(axis=1) == 0.0).all() and (frames.max(axis=1) == 1.0).all()


@pytest.mark.parametrize("method", METHODS)
def test_silence_and_a_constant_signal_give_zero_frames_not_nan(method):
    s = EncoderSettings()
    enc = PsdEncoder(s, method=method)
    for x in (np.zeros(FS // 4), np.full(FS // 4, 0.25), np.full(FS // 4, -1.0)):
        frames = enc.encode_signal(x)
        assert len(frames) == s.frame_count(x.size) > 0
        assert np.isfinite(frames).all() and not frames.any()
    assert CONSTANT_RANGE_PSD < 1e-20  # far below any real noise floor


def test_non_finite_samples_are_replaced_and_counted():
    s = EncoderSettings()
    enc = PsdEncoder(s)
    x = tone(400.0, 0.2).astype(np.float64)
    x[5000] = np.nan
    x[7000] = np.inf
    frames = enc.encode_signal(x)
    assert np.isfinite(frames).all()
    assert enc.nonfinite_samples == 2
    assert (frames.argmax(axis=1) == 15).all()


@pytest.mark.parametrize("rate_hz", [100.0, 125.0, 500.0])
def test_frame_grid_count_and_ends(rate_hz):
    s = EncoderSettings(control_rate_hz=rate_hz)
    n, hop = s.window_samples, s.hop_samples
    first = -(-n // hop) * hop
    assert s.first_frame_end_sample == first >= n
    for length in (0, first - 1, first, first + hop - 1, first + hop, 3 * FS + 17):
        ends = s.frame_end_samples(length)
        expected = np.arange(first, length + 1, hop)
        assert np.array_equal(ends, expected)
        assert len(PsdEncoder(s).encode_signal(np.zeros(length))) == ends.size == s.frame_count(length)


@pytest.mark.parametrize("method", METHODS)
def test_feed_reports_each_frame_with_its_end_sample(method):
    s = EncoderSettings(control_rate_hz=125.0)
    enc = PsdEncoder(s, method=method)
    x = tone(500.0, 0.3)
    got = enc.feed_indexed(x[:12_345]) + enc.feed_indexed(x[12_345:])
    assert [f.end_sample for f in got] == list(s.frame_end_samples(x.size))
    assert enc.samples_seen == x.size


@hyp_settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chunks=st.lists(st.integers(min_value=0, max_value=4000), min_size=1, max_size=60),
       rate=st.sampled_from([100.0, 125.0, 500.0]), method=st.sampled_from(METHODS))
def test_streaming_in_any_chunks_equals_batch_exactly(chunks, rate, method):
    s = EncoderSettings(control_rate_hz=rate)
    x = tone(350.0, 0.25, noise=0.2, seed=len(chunks))
    batch = PsdEncoder(s, method=method).encode_signal(x)
    enc = PsdEncoder(s, method=method)
    streamed, pos = [], 0
    for size in chunks * 8:  # cycle the drawn sizes (zeros included), then feed the remainder
        if pos >= x.size:
            break
        streamed += enc.feed(x[pos:pos + size])
        pos += size
    streamed += enc.feed(x[pos:])
    assert len(streamed) == len(batch)
    if streamed:
        assert np.array_equal(np.stack(streamed), batch)


def test_encode_signal_leaves_the_stream_alone_and_reset_restarts():
    s = EncoderSettings()
    x = tone(400.0, 0.3)
    enc = PsdEncoder(s)
    part = enc.feed(x[:20_000])
    enc.encode_signal(tone(300.0, 0.3))
    rest = enc.feed(x[20_000:])
    assert np.array_equal(np.stack(part + rest), PsdEncoder(s).encode_signal(x))
    enc.reset()
    assert enc.samples_seen == 0
    assert np.array_equal(np.stack(enc.feed(x)), PsdEncoder(s).encode_signal(x))


def test_feed_rejects_non_mono_or_non_numeric_input():
    enc = PsdEncoder(EncoderSettings())
    with pytest.raises(ValueError, match="1-D"):
        enc.feed(np.zeros((960, 2)))
    with pytest.raises(ValueError, match="numeric"):
        enc.feed(np.array(["a"] * 10))


# ------------------------------------------------------------------ settings


@pytest.mark.parametrize("kwargs, field, words", [
    (dict(window_s=0.005), "window_s", "shorter than one control period"),
    (dict(window_s=0.10001), "window_s", "whole number of samples"),
    (dict(window_s=-0.1), "window_s", "positive"),
    (dict(control_rate_hz=7.0), "control_rate_hz", "whole number of samples"),
    (dict(control_rate_hz=0.0), "control_rate_hz", "positive"),
    (dict(f_start_hz=255.0), "f_start_hz", "multiple of the bin width"),
    (dict(f_start_hz=60_000.0), "f_start_hz", "Nyquist"),
    (dict(n_bins=4800), "n_bins", "Nyquist"),
    (dict(n_bins=1), "n_bins", "at least 2"),
    (dict(n_bins=3.5), "n_bins", "whole number"),
    (dict(sample_rate_hz=0), "sample_rate_hz", "positive"),
    (dict(sample_rate_hz="96k"), "sample_rate_hz", "number"),
    (dict(window_s=float("nan")), "window_s", "finite"),
])
def test_bad_settings_are_rejected_naming_the_field(kwargs, field, words):
    with pytest.raises(EncoderConfigError) as err:
        EncoderSettings(**kwargs)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field} = ")
    assert words in str(err.value)
    assert isinstance(err.value, ConfigError)


def test_settings_round_trip_through_a_dict_and_compare_by_value():
    s = EncoderSettings(sample_rate_hz=48_000, window_s=0.05, control_rate_hz=500.0, f_start_hz=200.0, n_bins=20)
    d = s.to_dict()
    assert d == {"sample_rate_hz": 48_000, "window_s": 0.05, "control_rate_hz": 500.0, "f_start_hz": 200.0,
                 "n_bins": 20}
    assert EncoderSettings.from_dict(d) == s
    assert EncoderSettings.from_dict({}) == EncoderSettings()
    assert EncoderSettings(sample_rate_hz=96000.0, n_bins=np.int64(35)) == EncoderSettings()
    with pytest.raises(EncoderConfigError, match="hop_s"):
        EncoderSettings.from_dict({"hop_s": 0.01})


def test_unknown_method_is_rejected():
    with pytest.raises(ValueError, match="method"):
        PsdEncoder(EncoderSettings(), method="wavelet")
