"""Behaviour of the contact-microphone synthesis (afrg_robot_sim.sound)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from afrg_shared.config import ConfigError, load_config
from afrg_robot_sim.sound import (AMBIENT_OFF_DB, ContactMicrophone, MicrophoneSettings, SosFilter,
                                  bench_render)

FS = 96000
HOP = 960  # one 100 Hz control tick
WINDOW = 9600  # 0.1 s, like the PSD encoder: 10 Hz bins
BAND_FIRST_BIN, BAND_BINS = 25, 35  # 250 Hz ... 590 Hz
DISC_RADIUS_M = 0.0125
MU = 0.45

CLEAN = MicrophoneSettings(ambient_noise_db=AMBIENT_OFF_DB)


def contact_state(f_rot_hz: float, force_n: float) -> tuple[float, float, float]:
    """(omega, grinding power, normal force) of a contact at this speed and force."""
    omega = 2 * np.pi * f_rot_hz
    power = MU * force_n * omega * DISC_RADIUS_M
    return omega, power, force_n


def render_steady(mic: ContactMicrophone, state: tuple[float, float, float], seconds: float,
                  chunk: int = HOP) -> np.ndarray:
    knots = [np.full(2, v) for v in state]
    return np.concatenate([mic.render(*knots, chunk) for _ in range(int(round(seconds * FS / chunk)))])


def hann_psd(x: np.ndarray) -> np.ndarray:
    """Hann-windowed periodogram of the last 0.1 s, as the encoder computes it."""
    seg = x[-WINDOW:].astype(np.float64) * np.hanning(WINDOW)
    return np.abs(np.fft.rfft(seg)) ** 2


def welch_psd(x: np.ndarray) -> np.ndarray:
    """Average of Hann periodograms over consecutive 0.1 s windows."""
    segs = x[: x.size // WINDOW * WINDOW].reshape(-1, WINDOW).astype(np.float64)
    return (np.abs(np.fft.rfft(segs * np.hanning(WINDOW), axis=1)) ** 2).mean(axis=0)


def band_power(x: np.ndarray, lo_hz: float, hi_hz: float) -> float:
    p = welch_psd(x)
    f = np.fft.rfftfreq(WINDOW, 1 / FS)
    return float(p[(f >= lo_hz) & (f < hi_hz)].sum())


# --------------------------------------------------------------------------------------------
# Spectrum


@pytest.mark.parametrize("f_rot_hz, force_n", [(583.3, 0.0), (490.0, 2.0), (417.5, 3.0),
                                               (333.3, 5.0), (262.0, 7.0)])
def test_clean_psd_peak_in_band_is_within_one_bin_of_rotation_frequency(f_rot_hz, force_n):
    mic = ContactMicrophone(CLEAN, seed=4)
    x = render_steady(mic, contact_state(f_rot_hz, force_n), 0.3)
    band = hann_psd(x)[BAND_FIRST_BIN:BAND_FIRST_BIN + BAND_BINS]
    peak_hz = (BAND_FIRST_BIN + int(np.argmax(band))) * FS / WINDOW
    assert abs(peak_hz - f_rot_hz) <= 10.0


def test_torque_ripple_gives_sidebands_at_plus_minus_100_hz():
    f_rot = 420.0
    x = render_steady(ContactMicrophone(CLEAN, seed=1), contact_state(f_rot, 3.0), 1.0)
    p = welch_psd(x)
    median = np.median(p[BAND_FIRST_BIN:BAND_FIRST_BIN + BAND_BINS])
    for side in (f_rot - 100.0, f_rot + 100.0):
        assert p[int(round(side / 10))] > 10 * median  # > 10 dB above the grinding-noise floor
    no_ripple = dataclasses.replace(CLEAN, torque_ripple_depth=0.0)
    q = welch_psd(render_steady(ContactMicrophone(no_ripple, seed=1), contact_state(f_rot, 3.0), 1.0))
    assert q[32] < p[32] / 5 and q[52] < p[52] / 5


def line_prominence(x: np.ndarray, freqs_hz) -> np.ndarray:
    """PSD at each frequency's bin over the median of the 250-600 Hz band."""
    p = welch_psd(x)
    median = np.median(p[BAND_FIRST_BIN:BAND_FIRST_BIN + BAND_BINS]) + 1e-30
    return np.array([p[int(round(f / 10))] / median for f in freqs_hz])


def test_ambient_puts_tonal_lines_in_band_at_the_configured_frequencies():
    lines = (285.0, 377.0, 465.0, 1200.0)
    noisy = MicrophoneSettings(ambient_noise_db=85.0, ambient_line_frequencies_hz=lines,
                               ambient_line_levels_db=(-6.0, -6.0, -6.0, -6.0))
    in_band = [f for f in lines if 250.0 <= f < 600.0]
    assert len(in_band) == 3
    state = contact_state(583.3, 0.0)  # tool running free
    loud = line_prominence(render_steady(ContactMicrophone(noisy, seed=2), state, 1.0), in_band)
    assert np.all(loud > 10.0)  # > 10 dB above the band's floor
    clean = welch_psd(render_steady(ContactMicrophone(CLEAN, seed=2), state, 1.0))
    noisy_psd = welch_psd(render_steady(ContactMicrophone(noisy, seed=2), state, 1.0))
    bins = [int(round(f / 10)) for f in in_band]
    assert np.all(noisy_psd[bins] > 10.0 * clean[bins])  # the lines come from the ambient


def test_default_ambient_has_in_band_lines_and_louder_ambient_is_louder():
    s85 = MicrophoneSettings(ambient_noise_db=85.0)
    in_band = [f for f in s85.ambient_line_frequencies_hz if 250.0 <= f < 600.0]
    assert in_band, "the default ambient must interfere inside the encoder's band"
    stopped = (0.0, 0.0, 0.0)
    x85 = render_steady(ContactMicrophone(s85, seed=3), stopped, 1.0)
    assert np.all(line_prominence(x85, in_band) > 10.0)
    x95 = render_steady(ContactMicrophone(dataclasses.replace(s85, ambient_noise_db=95.0), seed=3),
                        stopped, 1.0)
    ratio_db = 20 * np.log10(np.std(x95) / np.std(x85))
    assert 8.0 < ratio_db < 12.0  # +10 dB ambient is ~ x3.16 in amplitude


def test_ambient_at_the_off_floor_and_tool_stopped_is_silent():
    x = render_steady(ContactMicrophone(CLEAN, seed=5), (0.0, 0.0, 0.0), 0.2)
    assert np.all(x == 0.0)


def test_impulses_raise_the_crest_factor_of_the_ambient():
    base = MicrophoneSettings(ambient_noise_db=85.0, impulse_rate_hz=0.0)
    hits = dataclasses.replace(base, impulse_rate_hz=20.0, impulse_level_db=30.0)
    stopped = (0.0, 0.0, 0.0)
    calm = render_steady(ContactMicrophone(base, seed=6), stopped, 1.0)
    knocked = render_steady(ContactMicrophone(hits, seed=6), stopped, 1.0)
    crest = lambda x: np.max(np.abs(x)) / np.std(x)  # noqa: E731
    assert crest(knocked) > 2 * crest(calm)


@pytest.mark.parametrize("ambient_db", [AMBIENT_OFF_DB, 85.0])
def test_grinding_noise_power_grows_with_grinding_power(ambient_db):
    settings = dataclasses.replace(CLEAN, ambient_noise_db=ambient_db, adc_bits=24)
    omega = 2 * np.pi * 420.0
    powers_w = [0.0, 10.0, 40.0, 100.0]
    high_band = []
    for p in powers_w:
        x = render_steady(ContactMicrophone(settings, seed=7), (omega, p, 3.0), 0.5)
        high_band.append(band_power(x, 5000.0, 15000.0))  # above the rotation harmonics
    assert all(b > a for a, b in zip(high_band, high_band[1:]))
    if ambient_db == AMBIENT_OFF_DB:
        assert high_band[0] < 1e-3 * high_band[1]  # out of contact: no grinding noise
        assert 10.0 / 1.5 < high_band[3] / high_band[1] < 10.0 * 1.5  # power ~ grinding power


# --------------------------------------------------------------------------------------------
# Electronics


@pytest.mark.parametrize("resonance_hz", [2200.0, 3800.0])
def test_piezo_resonance_and_high_pass_shape_the_grinding_noise(resonance_hz):
    bare = dataclasses.replace(CLEAN, structural_resonance_frequencies_hz=(), structural_resonance_q=(),
                               structural_resonance_gains=(), piezo_resonance_hz=resonance_hz,
                               adc_bits=24)
    x = render_steady(ContactMicrophone(bare, seed=12), (0.0, 60.0, 0.0), 1.0)  # noise only
    p = welch_psd(x)
    f = np.fft.rfftfreq(WINDOW, 1 / FS)
    smooth = np.convolve(p, np.ones(21) / 21, mode="same")
    search = (f > 1000.0) & (f < 8000.0)
    peak_hz = f[search][np.argmax(smooth[search])]
    assert abs(peak_hz - resonance_hz) < 0.1 * resonance_hz
    density = lambda lo, hi: p[(f >= lo) & (f < hi)].mean()  # noqa: E731
    assert density(0.9 * resonance_hz, 1.1 * resonance_hz) > 5 * density(400.0, 800.0)
    assert density(15000.0, 20000.0) < 1e-2 * density(400.0, 800.0)  # rolls off above
    assert density(10.0, 40.0) < 0.3 * density(400.0, 800.0)  # piezo C into the preamp R




def test_output_is_float32_within_range_and_unclipped_at_default_gain():
    x = render_steady(ContactMicrophone(CLEAN, seed=8), contact_state(300.0, 6.0), 0.5)
    assert x.dtype == np.float32
    assert np.max(np.abs(x)) < 0.9


def test_high_gain_clips_at_the_rails_and_stays_within_range():
    hot = dataclasses.replace(CLEAN, mic_gain_db=30.0)
    x = render_steady(ContactMicrophone(hot, seed=8), contact_state(300.0, 6.0), 0.5)
    assert np.all(x >= -1.0) and np.all(x <= 1.0)
    lsb = 2.0 ** -(hot.adc_bits - 1)
    at_rails = np.mean((x <= -1.0) | (x >= 1.0 - lsb))
    assert at_rails > 0.01


def test_samples_are_quantised_to_the_adc_resolution():
    coarse = dataclasses.replace(CLEAN, adc_bits=8)
    x = render_steady(ContactMicrophone(coarse, seed=9), contact_state(400.0, 3.0), 0.1)
    codes = x.astype(np.float64) * 2 ** 7
    assert np.array_equal(codes, np.round(codes))
    assert len(np.unique(codes)) > 20


# --------------------------------------------------------------------------------------------
# Determinism and chunking


NOISY = MicrophoneSettings(ambient_noise_db=92.0, impulse_rate_hz=10.0)


def ramp_knots(ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A process state at the tick instants: force ramps 0 -> 6 N, the tool slows down."""
    force = np.linspace(0.0, 6.0, ticks + 1)
    omega = 2 * np.pi * (583.0 - 46.0 * force)
    power = MU * force * omega * DISC_RADIUS_M
    return omega, power, force


def render_ticks(mic: ContactMicrophone, knots, chunk: int = HOP) -> np.ndarray:
    omega, power, force = knots
    return np.concatenate([mic.render(omega[i:i + 2], power[i:i + 2], force[i:i + 2], chunk)
                           for i in range(omega.size - 1)])


def test_same_seed_gives_identical_output_and_reset_replays_it():
    knots = ramp_knots(40)
    a = ContactMicrophone(NOISY, seed=11)
    first = render_ticks(a, knots)
    second = render_ticks(ContactMicrophone(NOISY, seed=11), knots)
    assert np.array_equal(first, second)
    a.reset()
    assert np.array_equal(render_ticks(a, knots), first)


def test_different_seeds_give_different_noise():
    stopped = (0.0, 0.0, 0.0)  # only the ambient: noise, lines, impacts
    x = render_steady(ContactMicrophone(NOISY, seed=1), stopped, 0.5)
    y = render_steady(ContactMicrophone(NOISY, seed=2), stopped, 0.5)
    assert not np.array_equal(x, y)
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.3
    grinding = (2 * np.pi * 400.0, 50.0, 3.0)
    x = render_steady(ContactMicrophone(CLEAN, seed=1), grinding, 0.2)
    y = render_steady(ContactMicrophone(CLEAN, seed=2), grinding, 0.2)
    assert not np.array_equal(x, y)


def test_one_long_chunk_equals_one_chunk_per_tick():
    fine = dataclasses.replace(NOISY, adc_bits=24)
    knots = ramp_knots(30)
    per_tick = render_ticks(ContactMicrophone(fine, seed=3), knots)
    whole = ContactMicrophone(fine, seed=3).render(*knots, n_samples=HOP * 30)
    lsb = 2.0 ** -23
    assert whole.shape == per_tick.shape
    assert np.max(np.abs(whole - per_tick)) <= 2 * lsb


def test_irregular_chunk_sizes_give_the_same_signal():
    fine = dataclasses.replace(NOISY, adc_bits=24)
    state = [np.full(2, v) for v in contact_state(400.0, 3.0)]
    total = 20000
    whole = ContactMicrophone(fine, seed=4).render(*state, n_samples=total)
    mic = ContactMicrophone(fine, seed=4)
    sizes = [1, 7, 333, 960, 4096, 17, 9000]
    sizes.append(total - sum(sizes))
    parts = np.concatenate([mic.render(*state, n_samples=n) for n in sizes])
    assert np.max(np.abs(whole - parts)) <= 2 * 2.0 ** -23


def test_chunk_boundaries_show_no_discontinuity():
    # deterministic part only (no noise), tool slowing down from tick to tick
    settings = dataclasses.replace(CLEAN, adc_bits=24)
    chunk = 96
    x = render_ticks(ContactMicrophone(settings, seed=5), ramp_knots(400), chunk=chunk).astype(float)
    steps = np.abs(np.diff(x))
    boundary = steps[chunk - 1::chunk]  # x[k*chunk] - x[k*chunk - 1]
    interior = np.delete(steps, np.arange(chunk - 1, steps.size, chunk))
    assert boundary.max() <= interior.max()
    assert boundary.mean() < 1.5 * interior.mean()


def test_fast_filter_kernel_matches_public_sosfilt_across_calls():
    sos = ContactMicrophone(CLEAN, seed=0)._chain_sos
    rng = np.random.default_rng(0)
    fast, public = SosFilter(sos, use_kernel=True), SosFilter(sos, use_kernel=False)
    for n in (5, 960, 123):
        x = rng.standard_normal(n)
        np.testing.assert_allclose(fast.process_inplace(x.copy()), public.process_inplace(x.copy()),
                                   rtol=1e-12, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize("overrides, field", [
    ({"piezo_resonance_hz": 5000.0}, "piezo_resonance_hz"),
    ({"piezo_resonance_q": 1.0}, "piezo_resonance_q"),
    ({"adc_bits": 4}, "adc_bits"),
    ({"sample_rate_hz": 96000.5}, "sample_rate_hz"),
    ({"mic_gain_db": float("nan")}, "mic_gain_db"),
    ({"ambient_noise_db": -3.0}, "ambient_noise_db"),
    ({"structural_resonance_q": (20.0, 25.0)}, "structural_resonance_q"),
    ({"ambient_line_frequencies_hz": (60000.0,), "ambient_line_levels_db": (0.0,)},
     "ambient_line_frequencies_hz"),
    ({"harmonic_relative_amplitudes": (0.5, 1.0)}, "harmonic_relative_amplitudes"),
    ({"preamp_input_resistance_kohm": 0.5}, "preamp_input_resistance_kohm"),
])
def test_bad_settings_are_rejected_naming_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field):
        MicrophoneSettings(**overrides)


def test_settings_load_through_load_config_with_bounds():
    s = load_config(MicrophoneSettings, data={"mic_gain_db": 12.0, "ambient_line_levels_db": [-3, -3, -3, -3, -3]},
                    env={})
    assert s.mic_gain_db == 12.0 and s.ambient_line_levels_db == (-3.0,) * 5
    with pytest.raises(ConfigError, match="piezo_resonance_q"):
        load_config(MicrophoneSettings, data={"piezo_resonance_q": 20.0}, env={})


@pytest.mark.parametrize("args", [
    (np.array([1.0]), np.array([1.0]), np.array([1.0]), 960),
    (np.array([1.0, 2.0]), np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0]), 960),
    (np.array([1.0, np.nan]), np.zeros(2), np.zeros(2), 960),
    (np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([0.0, np.inf, 0.0]), 960),
    (np.zeros(2), np.zeros(2), np.zeros(2), 0),
    (np.zeros((2, 2)), np.zeros(2), np.zeros(2), 960),
])
def test_bad_render_input_raises_value_error(args):
    with pytest.raises(ValueError):
        ContactMicrophone(CLEAN, seed=0).render(*args)


def test_bench_render_reports_cost_per_chunk():
    figures = bench_render(0.2)
    assert figures["chunk_samples"] == HOP and figures["chunks"] == 20
    assert 0 < figures["p50_us"] <= figures["p99_us"]
    assert figures["realtime_factor"] > 0


# --------------------------------------------------------------------------------------------
# Fast paths give the same signal


def varied_chunks(mic: ContactMicrophone, chunks: int = 60, seed: int = 2) -> np.ndarray:
    """Render chunks of varied knot counts, sizes and states (in and out of contact)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(chunks):
        k = (2, 3, 5)[i % 3]
        n = (960, 17, 4000, 1, 961)[i % 5]
        omega = 2 * np.pi * (260.0 + 320.0 * rng.random(k))
        power = 80.0 * rng.random(k) * (i % 4 != 0)
        force = 7.0 * rng.random(k) - 0.5
        out.append(mic.render(omega, power, force, n))
    return np.concatenate(out)


def test_dense_interpolation_bases_give_the_per_interval_polynomials_signal(monkeypatch):
    import afrg_robot_sim.sound as sound

    fine = dataclasses.replace(NOISY, adc_bits=24)
    dense = varied_chunks(ContactMicrophone(fine, seed=6))
    monkeypatch.setattr(sound, "MAX_DENSE_BASIS_ITEMS", 0)  # every chunk by interval polynomials
    by_interval = varied_chunks(ContactMicrophone(fine, seed=6))
    assert np.max(np.abs(dense - by_interval)) <= 2 * 2.0 ** -23


def test_lists_and_arrays_of_knots_render_the_same_chunk():
    knots = [np.array([2500.0, 2450.0, 2400.0]), np.array([30.0, 40.0, 50.0]), np.array([3.0, 3.5, 4.0])]
    as_arrays = ContactMicrophone(NOISY, seed=8).render(*knots, 960)
    as_lists = ContactMicrophone(NOISY, seed=8).render(*(k.tolist() for k in knots), 960)
    assert np.array_equal(as_arrays, as_lists)
    with pytest.raises(ValueError):
        ContactMicrophone(NOISY, seed=8).render([1.0, "x"], [0.0, 0.0], [0.0, 0.0], 960)
    with pytest.raises(ValueError):
        ContactMicrophone(NOISY, seed=8).render([1.0], [0.0], [0.0], 960)


def test_machine_lines_summed_into_one_loop_equal_the_lines_one_by_one():
    from afrg_robot_sim.sound import _LoopTable, _sine_loop, _summed_loops

    s = MicrophoneSettings()
    periods = [_sine_loop(f, 0.01, 0.3 * i, FS) for i, f in enumerate(s.ambient_line_frequencies_hz)]
    summed = _summed_loops(periods, reach=4096)
    assert len(summed) == 1  # the default lines share a 19200-sample period
    separate = [_LoopTable(p, reach=4096) for p in periods]
    for n in (4096, 1000, 4096, 333):
        want = sum(line.take(n) for line in separate)
        np.testing.assert_allclose(summed[0].take(n), want, rtol=0, atol=1e-15)
    # lines without a short common period stay one loop each
    assert len(_summed_loops([_sine_loop(f, 0.01, 0.0, FS) for f in (151.3, 299.7)], reach=4096)) == 2
