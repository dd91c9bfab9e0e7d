"""Contact-microphone sound of the simulated grinding cell (SPEC §5 "Sound").

The signal is synthesised from the physical process state only (tool speed, grinding power and
normal force); nothing here knows a force label or a target. The chain follows the hardware of
the paper's cell, a piezo disc on the tool bracket feeding an ADC at 96 kHz:

    mechanical vibration at the bracket                                       (volts at the piezo)
      rotation:   A(omega, F_n) * W(phase) * (1 + m cos(2 pi 100 Hz t))
                  W = sum_h r_h sin(h phase + theta_h): harmonics of omega / 2 pi with continuous
                  phase, fundamental dominant; the 100 Hz torque ripple of a universal motor on
                  50 Hz mains amplitude-modulates them, giving sidebands at f_rot +- 100 Hz;
                  A = imbalance (grows with omega^2) + disc run-out against the work (saturates
                  once the contact force exceeds the run-out force k_c * e)
      grinding:   white noise * k_g * sqrt(P_grind): broadband, power proportional to grinding
                  power, zero out of contact
      ambient:    pink-brown floor noise + tonal lines of other machines (some in the encoder's
                  250-600 Hz band) + random impacts (decaying noise bursts), at ambient_noise_db
    -> fixed structural resonances of bracket and tool (direct path + resonant modes)
    -> piezo disc: second-order resonance (2-4 kHz, Q 3-10), flat below it
    -> piezo capacitance into the preamp input resistance: first-order high-pass
    -> uncalibrated placement/preamp gain (mic_gain_db)
    -> ADC: full scale, quantisation to adc_bits, clipping at the rails

Chunking. :meth:`ContactMicrophone.render` takes the state at ``K >= 2`` evenly spaced instants
spanning the chunk (start and end included), interpolates it linearly to the samples and
integrates the rotation phase exactly for that piecewise-linear speed. Phase, filter states and
noise streams carry over between calls, so chunk boundaries are invisible. What is and is not
chunk-invariant (same state, different chunking):

* invariant exactly: every random element. Noise, ambient lines and impacts come from
  separate seeded streams produced in fixed blocks of :data:`BLOCK_SAMPLES` samples whose
  boundaries do not depend on how the caller chunks, so each sample gets the same random values
  however the audio is cut (the grinding-noise stream advances even out of contact for this);
* invariant up to float rounding (~1e-12 relative): the rotation phase (integrated per chunk
  and wrapped to one turn) and everything downstream of it; after the ADC a sample may differ by
  one LSB where it sits on a rounding boundary;
* not invariant: the state itself. A chunk only sees its knots, so one long chunk with two
  knots is a straight ramp between them, not the per-tick path. One long chunk whose knots are
  the tick instants (``n_samples`` a multiple of ``K - 1``) gives the per-tick signal.

Approximations made for speed (all far below the ADC's noise floor or the encoder's 10 Hz
bins): the harmonic waveform is read from a one-turn table of 65536 points (phase quantised
to 1/65536 turn, an error ~87 dB below the fundamental); white noise is uniform rather than
Gaussian (spectrally identical; the filters make it Gaussian-looking); fixed-frequency tones
(torque ripple, machine lines) loop a table holding a whole number of cycles, which is exact for
100 Hz at 96 kHz and otherwise moves a line by < 0.005 %.

Speed. At 960 samples a chunk numpy's per-call overhead (~1-3 us) outweighs the arithmetic, so
a chunk is a fixed, small number of array operations (~20). The state-independent parts
(ambient, ripple, white noise) are produced one block at a time and sliced; the machine lines
are summed into one loop table when they share a short common period. Per (knots, samples)
layout the interpolation is precomputed as fixed bases, so the table position (start plus the
exact integral of the piecewise-linear speed), the rotation amplitude and the grinding
amplitude are one matrix-vector product each (:class:`_Layout`; very long chunks with many
knots evaluate the per-interval polynomials instead; both give the same signal). All filters
are second-order sections designed once; the two IIR cascades (7 sections a sample in all)
are the largest single cost. scipy's public ``sosfilt`` costs ~100 us per call on this machine
in argument handling alone, so the compiled kernel behind it
(``scipy.signal._sosfilt._sosfilt``) is called directly when it is present and agrees with
``sosfilt`` on a test signal at import; otherwise ``sosfilt`` with ``zi`` is used; likewise
numpy's ``clip`` ufunc. :func:`bench_render` measures the cost per chunk.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy import signal

from afrg_shared.config import ConfigError, check_settings, setting

#: ``ambient_noise_db`` at or below this level turns all ambient sound off (clean conditions).
AMBIENT_OFF_DB = 0.0
#: Ambient level (dB(A)-like) at which the broadband floor noise has ``ambient_v_rms_at_ref``.
AMBIENT_REFERENCE_DB = 85.0
#: Samples per pre-generated block of the state-independent streams (~0.17 s at 96 kHz).
BLOCK_SAMPLES = 16 * 1024
#: Points of the one-turn waveform table of the rotation harmonics (a power of two).
WAVE_TABLE_POINTS = 1 << 16


# --------------------------------------------------------------------------------------------
# Settings


@dataclass(frozen=True)
class MicrophoneSettings:
    """Contact microphone, its mounting and the factory around it.

    Voltages are at the piezo for the reference placement, before ``mic_gain_db``. Defaults are
    chosen so that at the default gain a 3 N contact sits around -20 dBFS RMS (peaks near
    -10 dBFS), the fundamental is the brightest line of the 250-600 Hz band in clean conditions,
    and at 85 dB ambient the in-band machine lines are clearly visible but 8-20 dB weaker than
    it; at 95 dB they come within ~1-3 dB near stall or out of contact (a loud factory floor).
    """

    sample_rate_hz: int = setting(96000, lo=8000, hi=384000, help="ADC sample rate")
    # factory ambient
    ambient_noise_db: float = setting(
        85.0, lo=0.0, hi=130.0,
        help=f"factory ambient level, dB(A)-like; <= {AMBIENT_OFF_DB} turns ambient off")
    ambient_v_rms_at_ref: float = setting(
        0.02, lo=0.0, hi=10.0, help=f"broadband floor noise RMS at {AMBIENT_REFERENCE_DB} dB")
    ambient_slope_db_per_octave: float = setting(
        4.5, lo=3.0, hi=6.0, help="spectral slope of the floor noise: 3 pink ... 6 brown")
    ambient_line_frequencies_hz: tuple[float, ...] = setting(
        (150.0, 300.0, 415.0, 535.0, 1180.0), lo=1.0, hi=100000.0,
        help="tonal lines of other machines (transformer hum, fans, compressors)")
    ambient_line_levels_db: tuple[float, ...] = setting(
        (-6.0, -8.0, -4.0, -9.0, -6.0), lo=-200.0, hi=40.0,
        help="RMS of each line relative to the broadband floor noise RMS")
    impulse_rate_hz: float = setting(0.5, lo=0.0, hi=100.0, help="mean rate of random impacts")
    impulse_level_db: float = setting(
        20.0, lo=-100.0, hi=60.0, help="median impact peak relative to the floor noise RMS")
    impulse_decay_s: float = setting(0.004, lo=1e-4, hi=1.0, help="impact decay time constant")
    # sources on the tool
    reference_speed_rad_s: float = setting(
        3665.19, lo=1.0, hi=100000.0, help="speed at which the imbalance has its nominal level")
    imbalance_amplitude_v: float = setting(
        0.05, lo=0.0, hi=100.0, help="fundamental amplitude from rotor imbalance at reference speed")
    runout_amplitude_v: float = setting(
        0.06, lo=0.0, hi=100.0, help="fundamental amplitude from disc run-out at full engagement")
    runout_engagement_force_n: float = setting(
        0.3, lo=1e-3, hi=100.0, help="normal force at which run-out contact saturates (~k_c * e)")
    harmonic_relative_amplitudes: tuple[float, ...] = setting(
        (1.0, 0.35, 0.2, 0.12, 0.07, 0.04), lo=0.0, hi=1.0,
        help="amplitude of harmonics 1..H relative to the fundamental (first must be 1)")
    torque_ripple_frequency_hz: float = setting(100.0, lo=0.0, hi=1000.0,
                                                help="twice the mains frequency")
    torque_ripple_depth: float = setting(
        0.2, lo=0.0, hi=1.0, help="amplitude modulation depth of the rotation sound by the ripple")
    grinding_noise_v_rms_per_sqrt_w: float = setting(
        0.01, lo=0.0, hi=100.0, help="grinding noise RMS = this * sqrt(grinding power)")
    # structure, sensor, electronics
    structural_resonance_frequencies_hz: tuple[float, ...] = setting(
        (470.0, 1350.0, 2250.0), lo=1.0, hi=100000.0, help="bracket and tool modes")
    structural_resonance_q: tuple[float, ...] = setting((20.0, 25.0, 15.0), lo=0.5, hi=500.0)
    structural_resonance_gains: tuple[float, ...] = setting(
        (0.3, 1.2, 0.8), lo=0.0, hi=100.0, help="peak gain of each mode over the direct path")
    piezo_resonance_hz: float = setting(3000.0, lo=2000.0, hi=4000.0)
    piezo_resonance_q: float = setting(5.0, lo=3.0, hi=10.0)
    piezo_capacitance_nf: float = setting(15.0, lo=0.1, hi=10000.0)
    preamp_input_resistance_kohm: float = setting(
        100.0, lo=0.1, hi=100000.0, help="with the piezo capacitance sets the high-pass corner")
    mic_gain_db: float = setting(0.0, lo=-80.0, hi=80.0, help="uncalibrated placement + preamp gain")
    adc_bits: int = setting(16, lo=8, hi=24)
    adc_full_scale_v: float = setting(1.0, lo=1e-4, hi=100.0, help="input giving digital +-1")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if isinstance(getattr(self, f.name), list):  # keep the frozen settings hashable
                object.__setattr__(self, f.name, tuple(getattr(self, f.name)))
        check_settings(self)
        nyquist = self.sample_rate_hz / 2.0
        pairs = (("ambient_line_levels_db", "ambient_line_frequencies_hz"),
                 ("structural_resonance_q", "structural_resonance_frequencies_hz"),
                 ("structural_resonance_gains", "structural_resonance_frequencies_hz"))
        for name, ref in pairs:
            if len(getattr(self, name)) != len(getattr(self, ref)):
                raise ConfigError(f"{name} has {len(getattr(self, name))} entries but {ref} has "
                                  f"{len(getattr(self, ref))}; give one per frequency")
        for name in ("ambient_line_frequencies_hz", "structural_resonance_frequencies_hz"):
            for f in getattr(self, name):
                if f >= 0.45 * nyquist:
                    raise ConfigError(f"{name} = {f!r} must be below 0.45 * Nyquist "
                                      f"({0.45 * nyquist:g} Hz at sample_rate_hz = "
                                      f"{self.sample_rate_hz})")
        for name in ("piezo_resonance_hz", "torque_ripple_frequency_hz"):
            if getattr(self, name) >= 0.45 * nyquist:
                raise ConfigError(f"{name} = {getattr(self, name)!r} must be below 0.45 * Nyquist")
        amps = self.harmonic_relative_amplitudes
        if not amps or amps[0] != 1.0:
            raise ConfigError(f"harmonic_relative_amplitudes = {amps!r} must start with 1.0 "
                              "(the fundamental) ")
        if self.highpass_corner_hz >= self.piezo_resonance_hz:
            raise ConfigError(f"preamp_input_resistance_kohm = {self.preamp_input_resistance_kohm!r}"
                              f" with piezo_capacitance_nf = {self.piezo_capacitance_nf!r} puts the "
                              f"high-pass corner ({self.highpass_corner_hz:.0f} Hz) above the piezo "
                              "resonance")

    @property
    def highpass_corner_hz(self) -> float:
        """Corner of the piezo-capacitance / preamp-input high-pass, 1 / (2 pi R C)."""
        return 1.0 / (2.0 * math.pi * self.preamp_input_resistance_kohm * 1e3
                      * self.piezo_capacitance_nf * 1e-9)

    @property
    def ambient_on(self) -> bool:
        """Whether any ambient sound is synthesised."""
        return self.ambient_noise_db > AMBIENT_OFF_DB

    @property
    def ambient_v_rms(self) -> float:
        """Broadband floor noise RMS at the piezo for ``ambient_noise_db`` (0 when off)."""
        if not self.ambient_on:
            return 0.0
        return self.ambient_v_rms_at_ref * 10.0 ** ((self.ambient_noise_db - AMBIENT_REFERENCE_DB) / 20.0)


# --------------------------------------------------------------------------------------------
# Filters with carried state


def _load_sos_kernel() -> Callable | None:
    """scipy's compiled in-place sosfilt kernel, if present and equal to the public sosfilt."""
    try:
        from scipy.signal._sosfilt import _sosfilt as kernel  # private; checked below
    except ImportError:  # pragma: no cover - depends on the scipy build
        return None
    try:
        rng = np.random.default_rng(0)
        sos = signal.butter(4, 0.1, output="sos")
        x = rng.standard_normal(64)
        zi = rng.standard_normal((sos.shape[0], 2))
        want_y, want_zi = signal.sosfilt(sos, x, zi=zi)
        y = np.ascontiguousarray(x)[None, :].copy()
        z = np.ascontiguousarray(zi)[None, :, :].copy()
        kernel(np.ascontiguousarray(sos), y, z)
        if np.allclose(y[0], want_y, rtol=0, atol=1e-12) and np.allclose(z[0], want_zi, atol=1e-12):
            return kernel
    except Exception:  # pragma: no cover - any signature change means: use the public API
        return None
    return None  # pragma: no cover


_SOS_KERNEL = _load_sos_kernel()


def _load_clip_ufunc() -> Callable | None:
    """numpy's ``clip`` ufunc (``np.clip`` minus ~4 us of Python wrapper), if present and equal
    to ``np.minimum(np.maximum(x, lo), hi)``."""
    clip = getattr(getattr(np, "_core", None), "umath", None)
    clip = getattr(clip, "clip", None)
    if not isinstance(clip, np.ufunc):  # pragma: no cover - depends on the numpy version
        return None
    x = np.array([-5.0, -2.5, 0.0, 1.5, 2.5, 7.0])
    try:
        y = x.copy()
        clip(y, -2.0, 2.0, out=y)
    except Exception:  # pragma: no cover
        return None
    return clip if np.array_equal(y, np.minimum(np.maximum(x, -2.0), 2.0)) else None


_CLIP = _load_clip_ufunc()


class SosFilter:
    """A cascade of second-order sections whose state carries over between calls.

    Parameters
    ----------
    sos : (n_sections, 6) array
        As from ``scipy.signal`` (``output="sos"``).
    use_kernel : bool
        Use scipy's compiled kernel directly when available (fast); False forces the public
        ``scipy.signal.sosfilt`` with ``zi``.
    """

    def __init__(self, sos: np.ndarray, use_kernel: bool = True) -> None:
        self.sos = np.ascontiguousarray(np.asarray(sos, dtype=np.float64))
        self._kernel = _SOS_KERNEL if use_kernel else None
        self._zi = np.zeros((1, self.sos.shape[0], 2))

    def reset(self) -> None:
        self._zi[:] = 0.0

    def process_inplace(self, x: np.ndarray) -> np.ndarray:
        """Filter the C-contiguous float64 vector ``x`` in place (and return it)."""
        if not (x.flags.c_contiguous and x.flags.writeable and x.dtype == np.float64):
            raise ValueError("SosFilter.process_inplace needs a writeable C-contiguous float64 array")
        if self._kernel is not None:
            self._kernel(self.sos, x.reshape(1, -1), self._zi)
            return x
        y, zi = signal.sosfilt(self.sos, x, zi=self._zi[0])
        self._zi[0] = zi
        x[:] = y
        return x


def _resonances_sos(freqs_hz: tuple[float, ...], qs: tuple[float, ...], gains: tuple[float, ...],
                    fs: float) -> np.ndarray:
    """SOS of ``1 + sum_k g_k * peak_k(z)``: a direct path plus resonant modes in parallel,
    each mode a unity-peak band-pass at its frequency, as one cascade."""
    modes = [(signal.iirpeak(f, q, fs=fs), g) for f, q, g in zip(freqs_hz, qs, gains) if g > 0.0]
    if not modes:
        return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    den = np.array([1.0])
    for (_, a), _g in modes:
        den = np.polymul(den, a)
    num = den.copy()
    for i, ((b, _a), g) in enumerate(modes):
        term = g * np.asarray(b)
        for j, ((_, a_other), _g) in enumerate(modes):
            if j != i:
                term = np.polymul(term, a_other)
        num = np.polyadd(num, term)
    poles = np.concatenate([np.roots(a) for (_, a), _g in modes])
    zeros = np.roots(num)
    return signal.zpk2sos(zeros, poles, num[0] / den[0])


def _piezo_resonance_sos(f_hz: float, q: float, fs: float) -> np.ndarray:
    """Second-order low-pass with resonance peak Q at ``f_hz``: a piezo disc's mass-spring
    response (flat below, peak, -40 dB/decade above); bilinear with prewarping at ``f_hz``."""
    w0 = 2.0 * math.pi * f_hz / fs
    alpha = math.sin(w0) / (2.0 * q)
    cw = math.cos(w0)
    b = np.array([(1 - cw) / 2, 1 - cw, (1 - cw) / 2])
    a = np.array([1 + alpha, -2 * cw, 1 - alpha])
    return signal.tf2sos(b / a[0], a / a[0])


def _ambient_colour_sos(slope_db_per_octave: float, fs: float) -> np.ndarray:
    """Floor-noise colouring: alternating poles and zeros, log-spaced from 20 Hz to 20 kHz,
    whose pole-to-zero spacing sets the average slope (3 dB/oct pink ... 6 dB/oct brown)."""
    f_lo, f_hi = 20.0, min(20000.0, 0.4 * fs)
    pairs = 4  # two sections; the slope stays within 0.5 dB of a straight line
    step = (f_hi / f_lo) ** (1.0 / pairs)
    fraction = min(slope_db_per_octave / (20.0 * math.log10(2.0)), 0.999)
    poles_hz = f_lo * step ** np.arange(pairs)
    zeros_hz = poles_hz * step ** fraction
    z, p, k = signal.bilinear_zpk(-2 * np.pi * zeros_hz, -2 * np.pi * poles_hz,
                                  float(np.prod(poles_hz / zeros_hz)), fs)
    return signal.zpk2sos(z, p, k)


def _unit_rms_gain(sos: np.ndarray, n: int = 1 << 17) -> float:
    """Gain that makes the filter's output RMS 1 for unit-variance white input."""
    impulse = np.zeros(n)
    impulse[0] = 1.0
    h = signal.sosfilt(sos, impulse)
    return 1.0 / math.sqrt(float(np.sum(h * h)))


# --------------------------------------------------------------------------------------------
# State-independent streams, produced in fixed blocks so that chunking cannot change them

#: Standard deviation of uniformly distributed int16 values.
_INT16_STD = math.sqrt((65536.0 ** 2 - 1.0) / 12.0)


def _white_block(bits: np.random.PCG64, n: int, rms: float) -> np.ndarray:
    """``n`` samples of uniform white noise with the given RMS.

    Four int16 values per 64-bit draw of the bit generator: ~4x cheaper than ``random()`` and
    ~10x cheaper than ``standard_normal()``; spectrally the same, and the filters downstream make
    the distribution Gaussian-looking anyway.
    """
    words = bits.random_raw((n + 3) // 4)
    out = words.view(np.int16)[:n].astype(np.float64)
    out *= rms / _INT16_STD  # in place: no temporary block
    return out


class _BlockStream:
    """Serve consecutive samples of a stream that ``make_block()`` produces block by block."""

    def __init__(self, make_block: Callable[[], np.ndarray]) -> None:
        self._make_block = make_block
        self._block = np.empty(0)
        self._pos = 0

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` samples (a read-only view when they lie in one block)."""
        end = self._pos + n
        if end <= self._block.size:
            out = self._block[self._pos:end]
            self._pos = end
            return out
        parts = [self._block[self._pos:]]
        have = parts[0].size
        while have < n:
            self._block = self._make_block()
            self._pos = min(n - have, self._block.size)
            parts.append(self._block[:self._pos])
            have += self._pos
        return np.concatenate(parts)


class _LoopTable:
    """A periodic signal read from a table: one period of ``period`` samples, extended so that
    any chunk up to ``reach`` samples is a plain slice."""

    def __init__(self, period_samples: np.ndarray, reach: int = 4 * BLOCK_SAMPLES) -> None:
        self._period = period_samples.size
        reps = 1 + -(-reach // self._period)
        self._table = np.tile(period_samples, reps)
        self._pos = 0

    def take(self, n: int) -> np.ndarray:
        start = self._pos
        self._pos = (start + n) % self._period
        if start + n <= self._table.size:
            return self._table[start:start + n]
        return self._table.take(np.arange(start, start + n) % self._period)


def _loop_length(freq_hz: float, fs: float, min_s: float = 0.1) -> tuple[int, int]:
    """(cycles, samples) of the loop that best holds a whole number of cycles of ``freq_hz`` in
    a whole number of samples, at least ``min_s`` long. Exact when fs / f is a ratio of small
    integers (100 Hz at 96 kHz: 960 samples); otherwise the frequency is off by < 0.005 %."""
    c_min = max(1, math.ceil(freq_hz * min_s))
    cycles = np.arange(c_min, 4 * c_min + 1)
    samples = cycles * fs / freq_hz
    err = np.abs(samples - np.round(samples)) / samples
    best = int(np.argmin(err))
    return int(cycles[best]), int(round(samples[best]))


#: Longest common period (samples) up to which periodic lines are summed into one loop table.
MAX_SUMMED_LOOP_SAMPLES = 1 << 18


def _summed_loops(periods: list[np.ndarray], reach: int) -> list[_LoopTable]:
    """Loop tables serving the sum of the periodic signals ``periods`` (one period each).

    When their common period (the least common multiple of the loop lengths) is at most
    :data:`MAX_SUMMED_LOOP_SAMPLES` (the default machine lines: 150, 300, 415, 535 and 1180 Hz
    at 96 kHz share 19200 samples) one table holds their sum, so a block costs one addition
    instead of one per line; otherwise one table per line.
    """
    if not periods:
        return []
    common = math.lcm(*(p.size for p in periods))
    if len(periods) == 1 or common > MAX_SUMMED_LOOP_SAMPLES:
        return [_LoopTable(p, reach=reach) for p in periods]
    total = np.zeros(common)
    for p in periods:  # in the configured order
        total += np.tile(p, common // p.size)
    return [_LoopTable(total, reach=reach)]


def _sine_loop(freq_hz: float, amplitude: float, phase_rad: float, fs: float,
               offset: float = 0.0) -> np.ndarray:
    """One loop of ``offset + amplitude * sin(2 pi f t + phase)`` (see :func:`_loop_length`)."""
    if freq_hz <= 0.0 or amplitude == 0.0:
        return np.full(1024, offset + amplitude * math.sin(phase_rad))
    cycles, samples = _loop_length(freq_hz, fs)
    return offset + amplitude * np.sin(2 * np.pi * cycles * np.arange(samples) / samples + phase_rad)


# --------------------------------------------------------------------------------------------
# The microphone


def _knots(name: str, values: Any) -> list:
    """The knot values as a list of numbers (checked for finiteness by the caller)."""
    if type(values) is list:  # the cell's own buffers: no array round trip
        if len(values) < 2:
            raise ValueError(f"{name} must hold K >= 2 knots, got {len(values)}")
        return values
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or arr.shape[0] < 2:
        raise ValueError(f"{name} must be a 1-D array of K >= 2 knots, got shape {arr.shape}")
    return arr.tolist()


#: Largest knots x samples for which a chunk's interpolation bases are kept as dense matrices.
MAX_DENSE_BASIS_ITEMS = 1 << 18


class _Layout:
    """How a chunk of ``n`` samples sits on ``k`` evenly spaced knots.

    Sample ``j`` (1..n) lies ``since_j`` samples into knot interval ``seg_j`` (of ``seg_len``
    samples). Linear interpolation of knot values ``v`` is ``v @ hat``; the wave-table
    position, start plus the exact integral of the linearly interpolated speed, is
    ``[start, w_0 .. w_{k-1}] @ ramp``. Both bases are fixed per layout, so a chunk costs one
    matrix-vector product per quantity instead of a dozen array operations. Past
    :data:`MAX_DENSE_BASIS_ITEMS` the bases would be large; then :meth:`by_interval` evaluates
    the per-interval polynomials sample by sample instead.
    """

    def __init__(self, k: int, n: int, to_points: float, dense: bool) -> None:
        self.k, self.n, self.dense = k, n, dense
        j = np.arange(1, n + 1, dtype=float)
        self.seg_len = seg_len = n / (k - 1)  # samples per knot interval
        seg = np.minimum(np.floor(j / seg_len).astype(np.intp), k - 2)
        since = j - seg * seg_len
        self.counts = np.bincount(seg, minlength=k - 1)
        self.since = since
        self.to_points = to_points
        if dense:
            cols = np.arange(n)
            frac = since / seg_len
            hat = np.zeros((k, n))
            hat[seg, cols] = 1.0 - frac
            hat[seg + 1, cols] = frac
            ramp = np.zeros((k + 1, n))
            ramp[0] = 1.0  # times the start position
            # full intervals before the sample's: trapezoids of 0.5 * seg_len per end knot
            for i in range(k - 1):
                done = seg > i
                ramp[1 + i, done] += 0.5 * seg_len
                ramp[2 + i, done] += 0.5 * seg_len
            half_sq = since * since / (2.0 * seg_len)
            ramp[1 + seg, cols] += since - half_sq
            ramp[2 + seg, cols] += half_sq
            ramp[1:] *= to_points
            self.hat, self.ramp = hat, ramp
            self.pos, self.a, self.g = np.empty(n), np.empty(n), np.empty(n)  # scratch

    def by_interval(self, start: float, omega: list, amp: list, grind: list,
                    grinding: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Table position, amplitude and grinding amplitude per sample, from the polynomial of
        each knot interval in the samples since its first knot."""
        k, seg_len, to_points = self.k, self.seg_len, self.to_points
        integral = 0.0  # of omega since the chunk start, rad/s * samples
        coef = [[], [], [], [], [], [], []]
        for i in range(k - 1):
            w0, w1 = omega[i], omega[i + 1]
            coef[0].append(start + integral * to_points)
            coef[1].append(w0 * to_points)
            coef[2].append((w1 - w0) / (2.0 * seg_len) * to_points)
            coef[3].append(amp[i])
            coef[4].append((amp[i + 1] - amp[i]) / seg_len)
            coef[5].append(grind[i])
            coef[6].append((grind[i + 1] - grind[i]) / seg_len)
            integral += 0.5 * (w0 + w1) * seg_len
        c = np.array(coef)
        if k > 2:  # per sample (the intervals are consecutive runs); K == 2 broadcasts
            c = np.repeat(c, self.counts, axis=1)
        since = self.since
        pos = c[2] * since
        pos += c[1]
        pos *= since
        pos += c[0]
        a = c[4] * since
        a += c[3]
        g = None
        if grinding:
            g = c[6] * since
            g += c[5]
        return pos, a, g


class ContactMicrophone:
    """Renders the contact-microphone signal from the process state, chunk by chunk.

    Parameters
    ----------
    settings : MicrophoneSettings
    seed : int
        Seeds every random element (noise, ambient lines' phases, impacts, harmonic phases,
        ripple phase) through independent streams spawned from ``numpy.random.SeedSequence``.
    """

    def __init__(self, settings: MicrophoneSettings, seed: int) -> None:
        if not isinstance(settings, MicrophoneSettings):
            raise TypeError(f"settings must be MicrophoneSettings, not {type(settings).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed = {seed!r} must be a non-negative integer")
        self.settings = settings
        self.seed = int(seed)
        s = settings
        self._fs = float(s.sample_rate_hz)
        lsb_per_volt = 10.0 ** (s.mic_gain_db / 20.0) * 2.0 ** (s.adc_bits - 1) / s.adc_full_scale_v
        self._code_max = 2.0 ** (s.adc_bits - 1) - 1.0
        self._code_min = -(2.0 ** (s.adc_bits - 1))
        self._volts_per_code = 1.0 / 2.0 ** (s.adc_bits - 1)
        # chain: structure -> piezo resonance -> RC high-pass; gain and ADC scale folded in
        chain = np.vstack([
            _resonances_sos(s.structural_resonance_frequencies_hz, s.structural_resonance_q,
                            s.structural_resonance_gains, self._fs),
            _piezo_resonance_sos(s.piezo_resonance_hz, s.piezo_resonance_q, self._fs),
            signal.butter(1, s.highpass_corner_hz, btype="highpass", fs=self._fs, output="sos"),
        ])
        chain[0, :3] *= lsb_per_volt
        self._chain_sos = chain
        self._ambient_sos = _ambient_colour_sos(s.ambient_slope_db_per_octave, self._fs)
        self._ambient_sos[0, :3] *= _unit_rms_gain(self._ambient_sos)
        # source constants
        self._imbalance_v_per_rad2 = s.imbalance_amplitude_v / s.reference_speed_rad_s ** 2
        self._runout_v = s.runout_amplitude_v
        self._runout_force_n = s.runout_engagement_force_n
        self._grind_v_per_sqrt_w = s.grinding_noise_v_rms_per_sqrt_w
        self._to_points = WAVE_TABLE_POINTS / (2.0 * math.pi * self._fs)  # (rad/s * samples) -> points
        self._to_turns = 1.0 / (2.0 * math.pi * self._fs)
        self._harmonics = np.arange(1, len(s.harmonic_relative_amplitudes) + 1)
        self._cache: dict[tuple[int, int], _Layout] = {}
        self.reset()

    # ---------------------------------------------------------------- state

    def reset(self) -> None:
        """Back to the state right after construction: same seed, same signal again."""
        s = self.settings
        streams = np.random.SeedSequence(self.seed).spawn(4)
        bits_grind = np.random.PCG64(streams[0])
        bits_ambient = np.random.PCG64(streams[1])
        rng_impulse = np.random.Generator(np.random.PCG64(streams[2]))
        rng_phase = np.random.Generator(np.random.PCG64(streams[3]))

        # one turn of the harmonic waveform, with seeded harmonic phases
        theta_h = rng_phase.uniform(0.0, 2 * np.pi, self._harmonics.size)
        turn = np.arange(WAVE_TABLE_POINTS + 1) * (2 * np.pi / WAVE_TABLE_POINTS)
        table = (np.asarray(s.harmonic_relative_amplitudes)[:, None]
                 * np.sin(np.outer(self._harmonics, turn) + theta_h[:, None])).sum(axis=0)
        self._wave = table[:-1].copy()
        self._turns = float(rng_phase.uniform())  # rotation phase, in turns, wrapped to [0, 1)
        ripple_phase = float(rng_phase.uniform(0.0, 2 * np.pi))
        line_phases = rng_phase.uniform(0.0, 2 * np.pi, len(s.ambient_line_frequencies_hz))

        self._chain = SosFilter(self._chain_sos)
        # torque ripple: 1 + m cos(2 pi f_r t + psi), amplitude-modulating the rotation sound
        self._ripple = _LoopTable(_sine_loop(s.torque_ripple_frequency_hz, s.torque_ripple_depth,
                                             ripple_phase + np.pi / 2, self._fs, offset=1.0))
        self._grind_noise = _BlockStream(lambda: _white_block(bits_grind, BLOCK_SAMPLES, 1.0))

        self._ambient: _BlockStream | None = None
        if s.ambient_on:
            self._ambient = self._ambient_stream(bits_ambient, rng_impulse, line_phases)

    def _ambient_stream(self, bits: np.random.PCG64, rng_impulse: np.random.Generator,
                        line_phases: np.ndarray) -> _BlockStream:
        """Factory ambient, block by block: coloured floor noise + machine lines + impacts."""
        s = self.settings
        n = BLOCK_SAMPLES
        rms = s.ambient_v_rms
        colour = SosFilter(self._ambient_sos)
        line_amps = rms * math.sqrt(2.0) * 10.0 ** (np.asarray(s.ambient_line_levels_db) / 20.0)
        lines = _summed_loops([_sine_loop(f, amp, ph, self._fs)
                               for f, amp, ph in zip(s.ambient_line_frequencies_hz, line_amps, line_phases)],
                              reach=n)
        impacts_per_block = s.impulse_rate_hz * n / self._fs
        impact_peak = rms * 10.0 ** (s.impulse_level_db / 20.0)
        burst_len = max(1, int(math.ceil(9.0 * s.impulse_decay_s * self._fs)))  # down to 1e-4
        burst_shape = np.exp(-np.arange(burst_len) / (s.impulse_decay_s * self._fs))
        pending = np.zeros(0)  # tail of bursts that started in an earlier block

        def ambient_block() -> np.ndarray:
            nonlocal pending
            out = colour.process_inplace(_white_block(bits, n, rms))
            for line in lines:
                out += line.take(n)
            count = int(rng_impulse.poisson(impacts_per_block)) if impacts_per_block > 0 else 0
            if count:
                # impacts: exponentially decaying noise bursts at Poisson times
                buf = np.zeros(n + burst_len)
                buf[:pending.size] += pending
                starts = rng_impulse.integers(0, n, count)
                peaks = impact_peak * rng_impulse.lognormal(0.0, 0.5, count)
                for start, peak in zip(starts.tolist(), peaks.tolist()):
                    noise = rng_impulse.uniform(-math.sqrt(3.0), math.sqrt(3.0), burst_len)
                    buf[start:start + burst_len] += (peak * burst_shape) * noise
                out += buf[:n]
                pending = buf[n:]
            elif pending.size:
                m = min(pending.size, n)
                out[:m] += pending[:m]
                pending = pending[m:]
            return out

        return _BlockStream(ambient_block)

    # ---------------------------------------------------------------- rendering

    def _layout(self, k: int, n: int) -> "_Layout":
        """The interpolation bases of a chunk of ``n`` samples with ``k`` knots, cached."""
        key = (k, n)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        layout = _Layout(k, n, self._to_points, dense=k * n <= MAX_DENSE_BASIS_ITEMS)
        if len(self._cache) > 16:
            self._cache.clear()
        self._cache[key] = layout
        return layout

    def _table_lookup(self, pos: np.ndarray) -> np.ndarray:
        """The harmonic waveform at table positions ``pos`` (>= 0; wrapped to one turn)."""
        idx = pos.astype(np.intp)
        np.bitwise_and(idx, WAVE_TABLE_POINTS - 1, out=idx)
        return self._wave.take(idx)

    def render(self, omega_rad_s: np.ndarray, grinding_power_w: np.ndarray,
               normal_force_n: np.ndarray, n_samples: int) -> np.ndarray:
        """Samples of the next chunk.

        Parameters
        ----------
        omega_rad_s, grinding_power_w, normal_force_n : (K,) arrays or lists of numbers, K >= 2
            Tool speed, grinding power F_t * v_r and normal force at K evenly spaced instants
            spanning the chunk, its start (the previous chunk's end) and its end included.
            The sign of the speed is ignored (the sound does not depend on the direction of
            rotation); negative power or force (no contact) count as zero.
        n_samples : int
            Samples in the chunk; sample j (1..n) lies at start + j / n of the chunk.

        Returns
        -------
        (n_samples,) float32 in [-1, 1]

        Raises
        ------
        ValueError
            On arrays of different or too short length, non-finite values, or n_samples < 1.
        """
        omega = _knots("omega_rad_s", omega_rad_s)
        power = _knots("grinding_power_w", grinding_power_w)
        force = _knots("normal_force_n", normal_force_n)
        k = len(omega)
        if len(power) != k or len(force) != k:
            raise ValueError("omega_rad_s, grinding_power_w and normal_force_n must have the same "
                             f"length, got {k}, {len(power)}, {len(force)}")
        try:
            finite = all(map(math.isfinite, omega + power + force))
        except TypeError:
            raise ValueError("omega_rad_s, grinding_power_w and normal_force_n must be numbers") from None
        if not finite:
            raise ValueError("omega_rad_s, grinding_power_w and normal_force_n must be finite")
        if type(n_samples) is not int and (isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer))):
            raise ValueError(f"n_samples = {n_samples!r} must be a positive integer")
        n = int(n_samples)
        if n < 1:
            raise ValueError(f"n_samples = {n_samples!r} must be a positive integer")
        lay = self._layout(k, n)

        # Knot values (plain floats: K is small): speed; fundamental amplitude = rotor imbalance
        # (centrifugal, ~omega^2) plus disc run-out against the work, which saturates once the
        # contact force exceeds the run-out force; grinding-noise amplitude ~ sqrt(power).
        imbalance, runout, runout_force = self._imbalance_v_per_rad2, self._runout_v, self._runout_force_n
        gv = self._grind_v_per_sqrt_w
        expm1, sqrt = math.expm1, math.sqrt
        speed, amp, grind = [], [], []
        for w, p, f in zip(omega, power, force):  # one pass over the knots
            w = abs(w)
            speed.append(w)
            amp.append(imbalance * w * w + runout * -expm1(-(f if f > 0.0 else 0.0) / runout_force))
            grind.append(gv * sqrt(p) if p > 0.0 else 0.0)
        omega = speed
        start = self._turns * WAVE_TABLE_POINTS + 0.5  # + 0.5: round to the nearest point
        # the phase carried to the next chunk: exact integral of the piecewise-linear speed
        seg_len = lay.seg_len
        integral = 0.0  # rad/s * samples
        w0 = omega[0]
        for w1 in omega[1:]:
            integral += 0.5 * (w0 + w1) * seg_len
            w0 = w1
        end_turns = self._turns + integral * self._to_turns
        self._turns = end_turns - math.floor(end_turns)
        grinding = any(grind)

        # rotation harmonics from the one-turn table (phase quantised to 1/65536 turn: the error
        # is broadband at about -87 dB re the fundamental, far below the ADC noise floor)
        if lay.dense:
            # table position and amplitudes: knot values times the layout's fixed bases
            pos, a, g = lay.pos, lay.a, lay.g
            coef = np.array([start, *omega, *amp, *grind])  # one array for the three products
            np.dot(coef[:k + 1], lay.ramp, out=pos)
            np.dot(coef[k + 1:2 * k + 1], lay.hat, out=a)
            x = self._table_lookup(pos)
            x *= a
            x *= self._ripple.take(n)
            noise = self._grind_noise.take(n)  # always advanced: the stream stays aligned with time
            if grinding:
                np.dot(coef[2 * k + 1:], lay.hat, out=g)
                g *= noise
                x += g
        else:
            pos, a, g = lay.by_interval(start, omega, amp, grind, grinding)
            x = self._table_lookup(pos)
            x *= a
            x *= self._ripple.take(n)
            noise = self._grind_noise.take(n)  # always advanced: the stream stays aligned with time
            if grinding:
                g *= noise
                x += g
        if self._ambient is not None:
            x += self._ambient.take(n)

        # structure, piezo, high-pass, gain -> ADC codes; quantise and clip
        self._chain.process_inplace(x)
        np.rint(x, out=x)
        if _CLIP is not None:
            _CLIP(x, self._code_min, self._code_max, out=x)
        else:  # pragma: no cover - depends on the numpy version
            np.minimum(x, self._code_max, out=x)
            np.maximum(x, self._code_min, out=x)
        x *= self._volts_per_code  # codes * 2^-(bits-1): exact, and exact in float32
        return x.astype(np.float32)  # (a same-type multiply then a cast beats a casting multiply)


# --------------------------------------------------------------------------------------------
# Benchmark


def bench_render(seconds: float = 10.0, *, control_rate_hz: float = 100.0, knots: int = 2,
                 settings: MicrophoneSettings | None = None, seed: int = 0) -> dict:
    """Cost of :meth:`ContactMicrophone.render` per control tick with ambient on.

    The state sweeps the paper's working range (f_rot 260-583 Hz, 0-7 N, up to ~100 W) and
    each tick renders ``sample_rate_hz / control_rate_hz`` samples from ``knots`` states
    spanning that tick (the simulator passes its process sub-steps: 3 knots at 100 Hz with
    5 ms sub-steps).

    Returns
    -------
    dict
        ``chunk_samples``, ``chunks``, ``mean_us``, ``p50_us``, ``p99_us`` (wall time per
        chunk), ``cpu_mean_us`` (this thread's CPU time per chunk: excludes time lost to other
        processes on a shared machine) and ``realtime_factor`` (audio seconds rendered per wall
        second, from ``mean_us``).
    """
    s = settings or MicrophoneSettings()
    mic = ContactMicrophone(s, seed)
    n = int(round(s.sample_rate_hz / control_rate_hz))
    ticks = max(1, int(round(seconds * control_rate_hz)))
    if knots < 2:
        raise ValueError(f"knots = {knots!r} must be >= 2")
    step = knots - 1
    t = np.arange(ticks * step + 1) / (control_rate_hz * step)
    force = 3.5 + 3.5 * np.sin(2 * np.pi * 0.2 * t)
    omega = 2 * np.pi * (583.0 - 46.0 * force)
    power = 0.45 * force * omega * 0.0125
    for i in range(min(ticks, 20)):  # warm caches and the first blocks
        span = slice(i * step, i * step + knots)
        mic.render(omega[span], power[span], force[span], n)
    mic.reset()
    costs = np.empty(ticks)
    clock = time.perf_counter
    cpu_start = time.thread_time()
    for i in range(ticks):
        span = slice(i * step, i * step + knots)
        t0 = clock()
        mic.render(omega[span], power[span], force[span], n)
        costs[i] = clock() - t0
    cpu_mean = (time.thread_time() - cpu_start) / ticks
    mean = float(costs.mean())
    return {"chunk_samples": n, "chunks": ticks, "knots": knots, "mean_us": mean * 1e6,
            "p50_us": float(np.percentile(costs, 50)) * 1e6,
            "p99_us": float(np.percentile(costs, 99)) * 1e6,
            "cpu_mean_us": cpu_mean * 1e6,
            "realtime_factor": (n / s.sample_rate_hz) / mean}
