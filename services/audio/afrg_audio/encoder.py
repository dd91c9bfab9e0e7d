"""Real-time PSD encoder (paper, "Real-Time PSD Encoder"; SPEC §3).

At every control tick the encoder takes the last ``window_s`` seconds of audio, applies a
periodic Hann window, computes the one-sided power spectral density, keeps ``n_bins`` bins of
width ``df = 1 / window_s`` starting at ``f_start_hz`` and min-max normalises the frame to
[0, 1]. The same object serves the live service (``feed``, any chunk size) and offline
training (``encode_signal``); both give bit-identical frames.

Frame grid
    Frame ``i`` covers samples ``[(i+1)*hop - N, (i+1)*hop)`` with ``N = window_s * fs`` and
    ``hop = fs / control_rate_hz``. Frames whose window would start before sample 0 are not
    produced, so the first frame ends at the first multiple of ``hop`` that is ``>= N``.

PSD scaling
    ``P[k] = c_k * |sum_n x[n] w[n] exp(-2 pi i k n / N)|^2 / (fs * sum_n w[n]^2)`` in
    (full scale)^2 / Hz, with ``w`` the periodic Hann window and ``c_k = 2`` (one-sided) except
    ``c_k = 1`` at DC and Nyquist. This is ``scipy.signal.periodogram(x, fs, window="hann",
    scaling="density", detrend=False)``. Min-max normalisation removes the scale, but it is
    documented so the un-normalised figures (``psd_density``) mean something.

Constant frames
    If ``max(P) - min(P) <= CONSTANT_RANGE_PSD`` (silence, a DC offset, digital zero) the
    frame is all zeros: a defined output, never NaN.

Two exact ways to the same bins
    ``"fft"``: ``numpy.fft.rfft`` of the windowed segment, keep the band. ``"blocks"`` (the
    default when it fits): the band needs 35 of 4801 bins, so the encoder keeps a rectangular
    DFT of those bins (plus one either side) per block of ``gcd(N, hop)`` samples in global
    phase, sums the blocks of the window and applies the Hann window in the frequency domain
    (``H_k = R_k/2 - R_{k-1}/4 - R_{k+1}/4``). Each frame then costs one small matrix-vector
    product over the *new* samples instead of an FFT over the whole window. It is not a
    recursive sliding DFT: every frame is a fresh sum of stored block terms, so nothing drifts.
    ``afrg bench encoder`` measures both.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import numpy as np

from afrg_shared.config import ConfigError

#: A frame whose PSD spans less than this ((full scale)^2/Hz) is "constant" and encodes as
#: zeros. Far below the quantisation noise of 24-bit audio (~2.5e-20 /Hz at 96 kHz) and far
#: above the rounding residue of a DC offset (~1e-33 /Hz).
CONSTANT_RANGE_PSD = 1e-24

#: The block kernel is chosen when its blocks have at least this many samples ...
_MIN_BLOCK_SAMPLES = 32
#: ... and its tables stay below this size (bytes).
_MAX_BLOCK_TABLE_BYTES = 64 * 1024 * 1024

METHODS = ("auto", "blocks", "fft")


class EncoderConfigError(ConfigError):
    """An inconsistent encoder setting; ``field`` names it (e.g. ``"window_s"``)."""

    def __init__(self, field: str, value: Any, problem: str) -> None:
        self.field = field
        self.value = value
        self.problem = problem
        super().__init__(f"{field} = {value!r} {problem}")

    def with_path(self, path: str) -> ConfigError:
        """The same error naming the field by its dotted path in a larger config."""
        return ConfigError(f"{path} = {self.value!r} {self.problem}")


def _whole(value: float, tol: float = 1e-6) -> int | None:
    """``round(value)`` if ``value`` is a whole number (within ``tol``), else ``None``."""
    r = round(value)
    return int(r) if abs(value - r) <= tol * max(1.0, abs(value)) else None


@dataclass(frozen=True)
class EncoderSettings:
    """Everything that defines the encoding; frozen, validated, equal by value.

    Stored with trained models (``to_dict`` / ``from_dict``) so inference encodes exactly
    like training did.
    """

    sample_rate_hz: int = 96000
    window_s: float = 0.1
    control_rate_hz: float = 100.0
    f_start_hz: float = 250.0
    n_bins: int = 35

    def __post_init__(self) -> None:
        def number(name: str, integer: bool) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise EncoderConfigError(name, v, "must be a number")
            if not math.isfinite(float(v)):
                raise EncoderConfigError(name, v, "must be finite")
            if integer:
                if _whole(float(v), 0.0) is None:
                    raise EncoderConfigError(name, v, "must be a whole number")
                object.__setattr__(self, name, int(v))
            else:
                object.__setattr__(self, name, float(v))
            return getattr(self, name)

        fs = number("sample_rate_hz", True)
        window_s = number("window_s", False)
        f_c = number("control_rate_hz", False)
        f_start = number("f_start_hz", False)
        n_bins = number("n_bins", True)

        if fs <= 0:
            raise EncoderConfigError("sample_rate_hz", fs, "must be positive")
        if window_s <= 0:
            raise EncoderConfigError("window_s", window_s, "must be positive")
        if f_c <= 0:
            raise EncoderConfigError("control_rate_hz", f_c, "must be positive")
        if n_bins < 2:
            raise EncoderConfigError("n_bins", n_bins, "must be at least 2 (min-max normalisation needs two bins)")
        if f_start < 0:
            raise EncoderConfigError("f_start_hz", f_start, "must not be negative")
        window_n = _whole(window_s * fs)
        if window_n is None:
            raise EncoderConfigError("window_s", window_s,
                                     f"is not a whole number of samples at {fs} Hz ({window_s * fs:.6g} samples)")
        if window_n < 2:
            raise EncoderConfigError("window_s", window_s, f"is shorter than 2 samples at {fs} Hz")
        hop = _whole(fs / f_c)
        if hop is None:
            raise EncoderConfigError("control_rate_hz", f_c,
                                     f"gives a hop of {fs / f_c:.6g} samples at {fs} Hz; the control rate must "
                                     "divide the sample rate into a whole number of samples")
        if window_n < hop:
            raise EncoderConfigError("window_s", window_s,
                                     f"is shorter than one control period (1/{f_c:g} Hz = {hop} samples); "
                                     "audio between the windows would be ignored")
        first_bin = _whole(f_start * window_s)
        if first_bin is None:
            raise EncoderConfigError("f_start_hz", f_start,
                                     f"is not a multiple of the bin width df = 1/window_s = {1 / window_s:g} Hz")
        nyquist = fs / 2
        if first_bin > window_n // 2:
            raise EncoderConfigError("f_start_hz", f_start, f"is beyond the Nyquist frequency {nyquist:g} Hz")
        last_bin = first_bin + n_bins - 1
        if last_bin > window_n // 2:
            raise EncoderConfigError("n_bins", n_bins,
                                     f"bins from f_start_hz = {f_start:g} Hz reach {last_bin / window_s:g} Hz, "
                                     f"beyond the Nyquist frequency {nyquist:g} Hz")

    # ------------------------------------------------------------------ derived figures

    @property
    def window_samples(self) -> int:
        """N: samples per analysis window."""
        return int(round(self.window_s * self.sample_rate_hz))

    @property
    def hop_samples(self) -> int:
        """Samples per control period (distance between frame ends)."""
        return int(round(self.sample_rate_hz / self.control_rate_hz))

    @property
    def df_hz(self) -> float:
        """Bin width, 1 / window_s."""
        return 1.0 / self.window_s

    @property
    def first_bin(self) -> int:
        """DFT index of the first kept bin."""
        return int(round(self.f_start_hz * self.window_s))

    @property
    def bin_frequencies_hz(self) -> np.ndarray:
        """Centre frequency of every kept bin."""
        return (self.first_bin + np.arange(self.n_bins)) * self.df_hz

    @property
    def first_frame_end_sample(self) -> int:
        """Exclusive end sample of the first frame: the first hop multiple >= N."""
        hop = self.hop_samples
        return -(-self.window_samples // hop) * hop

    def frame_count(self, n_samples: int) -> int:
        """Frames a signal of ``n_samples`` samples yields."""
        first = self.first_frame_end_sample
        return 0 if n_samples < first else (n_samples - first) // self.hop_samples + 1

    def frame_end_samples(self, n_samples: int) -> np.ndarray:
        """Exclusive end sample of every frame of a signal of ``n_samples`` samples."""
        return self.first_frame_end_sample + self.hop_samples * np.arange(self.frame_count(n_samples),
                                                                           dtype=np.int64)

    # ------------------------------------------------------------------ persistence

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EncoderSettings":
        """Inverse of :meth:`to_dict`; missing keys take defaults, unknown keys are an error."""
        if not isinstance(data, Mapping):
            raise EncoderConfigError("encoder settings", data, "must be a mapping")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise EncoderConfigError(unknown[0], data[unknown[0]], f"is not an encoder setting (known: {sorted(known)})")
        return cls(**dict(data))


class EncodedFrame(NamedTuple):
    """One frame and where it ends: its window is ``[end_sample - N, end_sample)``."""

    end_sample: int
    psd: np.ndarray  # float32 (n_bins,), in [0, 1]


# --------------------------------------------------------------------------------------------
# Kernels: turn samples into un-normalised PSD bins. State lives in the per-stream objects.


def periodic_hann(n: int) -> np.ndarray:
    """The DFT-even Hann window (``scipy.signal.get_window("hann", n)``)."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


def _density_scale(settings: EncoderSettings, window: np.ndarray) -> np.ndarray:
    """Per-bin factor turning |DFT|^2 into a one-sided density."""
    n = settings.window_samples
    k = settings.first_bin + np.arange(settings.n_bins)
    two_sided = (k == 0) | ((n % 2 == 0) & (k == n // 2))
    return np.where(two_sided, 1.0, 2.0) / (settings.sample_rate_hz * float(np.sum(window ** 2)))


class _BlockKernel:
    """Band-limited DFT from per-block terms (see module docstring).

    ``tables[p]`` maps the samples of block ``p`` (mod the window) to the real and imaginary
    parts of ``G_k = sum_g x[g] exp(-2 pi i k g / N)`` (global phase, rectangular window) for
    the band plus one bin either side. ``combine[p]`` turns the window's summed ``G`` into the
    real and imaginary parts of the Hann-windowed DFT, already multiplied by the square root
    of the density scale, for a window that starts at block ``p``.
    """

    def __init__(self, settings: EncoderSettings, scale: np.ndarray) -> None:
        n = settings.window_samples
        hop = settings.hop_samples
        self.block = math.gcd(n, hop)
        self.n_blocks = n // self.block
        self.n_bins = settings.n_bins
        ks = np.arange(settings.first_bin - 1, settings.first_bin + settings.n_bins + 1, dtype=np.int64)
        self.n_terms = k = ks.size
        g = np.arange(n, dtype=np.int64)
        # exact integer phase (k*g mod N) keeps the tables accurate for any k and N
        angle = (2.0 * np.pi / n) * ((ks[:, None] * g[None, :]) % n)
        cos_t = np.cos(angle).reshape(k, self.n_blocks, self.block)
        sin_t = np.sin(angle).reshape(k, self.n_blocks, self.block)
        self.tables = np.ascontiguousarray(
            np.concatenate([cos_t, -sin_t], axis=0).transpose(1, 0, 2))  # (n_blocks, 2K, B)
        self.ones = np.ones(self.n_blocks)
        root_scale = np.sqrt(scale)
        self.combine: dict[int, np.ndarray] = {}
        for end in range(-(-n // hop) * hop, -(-n // hop) * hop + n * hop // math.gcd(n, hop) + 1, hop):
            p = (end // self.block) % self.n_blocks  # window start mod N is end mod N
            if p in self.combine:
                continue
            z = np.exp(2j * np.pi * p * self.block / n)
            c = np.zeros((self.n_bins, k), dtype=np.complex128)
            rows = np.arange(self.n_bins)
            c[rows, rows] = -0.25 * np.conjugate(z)  # G_{k-1}
            c[rows, rows + 1] = 0.5                  # G_k
            c[rows, rows + 2] = -0.25 * z            # G_{k+1}
            c *= root_scale[:, None]
            self.combine[p] = np.ascontiguousarray(np.block([[c.real, -c.imag], [c.imag, c.real]]))
        self.scratch = np.empty(self.block)
        self.summed = np.empty(2 * k)
        self.h = np.empty(2 * self.n_bins)

    @staticmethod
    def table_bytes(settings: EncoderSettings) -> int:
        return 2 * (settings.n_bins + 2) * settings.window_samples * 8

    def new_state(self) -> np.ndarray:
        return np.zeros((self.n_blocks, 2 * self.n_terms))

    def consume_block(self, state: np.ndarray, block_index: int, samples: np.ndarray) -> None:
        p = block_index % self.n_blocks
        np.copyto(self.scratch, samples)  # one buffer: BLAS sees the same alignment every time
        np.dot(self.tables[p], self.scratch, out=state[p])

    def density(self, state: np.ndarray, end_block: int) -> np.ndarray:
        """One-sided PSD of the band for the window ending before block ``end_block``."""
        np.dot(self.ones, state, out=self.summed)
        h = np.dot(self.combine[end_block % self.n_blocks], self.summed, out=self.h)
        np.multiply(h, h, out=h)
        return h[:self.n_bins] + h[self.n_bins:]


class _FftKernel:
    """Straightforward reference: window the segment and take ``numpy.fft.rfft``."""

    def __init__(self, settings: EncoderSettings) -> None:
        self.n = settings.window_samples
        self.window = periodic_hann(self.n)
        self.lo = settings.first_bin
        self.hi = settings.first_bin + settings.n_bins
        self.scratch = np.empty(self.n)
        self.spectrum = np.empty(self.n // 2 + 1, dtype=np.complex128)

    def power_of_segment(self, segment: np.ndarray) -> np.ndarray:
        np.multiply(segment, self.window, out=self.scratch)
        np.fft.rfft(self.scratch, out=self.spectrum)
        band = self.spectrum[self.lo:self.hi]
        return band.real * band.real + band.imag * band.imag


def psd_density(segment: np.ndarray, settings: EncoderSettings) -> np.ndarray:
    """Un-normalised one-sided PSD of the band for one window of ``N`` samples (reference)."""
    segment = np.asarray(segment, dtype=np.float64)
    if segment.shape != (settings.window_samples,):
        raise ValueError(f"segment must have {settings.window_samples} samples, got shape {segment.shape}")
    kernel = _FftKernel(settings)
    return kernel.power_of_segment(segment) * _density_scale(settings, kernel.window)


def normalise_frame(power: np.ndarray) -> np.ndarray:
    """Min-max normalise to float32 [0, 1]; a constant frame gives zeros."""
    values = power.tolist()  # Python min/max beat numpy's per-call overhead on ~35 values
    lo = min(values)
    span = max(values) - lo
    out = np.zeros(power.shape, dtype=np.float32)
    if not span > CONSTANT_RANGE_PSD:  # also catches NaN
        return out
    # power - lo >= 0 exactly and the largest element divides to exactly 1: no clip needed
    np.divide(power - lo, span, out=out, casting="same_kind")
    return out


# --------------------------------------------------------------------------------------------


class _Stream:
    """Streaming state of one signal (sample counter, partial block, ring)."""

    def __init__(self, encoder: "PsdEncoder") -> None:
        self.samples_seen = 0
        if encoder.method == "blocks":
            self.block_state = encoder._blocks.new_state()
            self.pending = np.empty(encoder._blocks.block)
        else:
            self.history = np.zeros(encoder.settings.window_samples)  # ring of the last N samples
        self.pending_fill = 0
        self.blocks_done = 0


class PsdEncoder:
    """Streaming PSD encoder; see the module docstring for the frame grid and scaling.

    Parameters
    ----------
    settings
        The encoding.
    method
        ``"auto"`` (block kernel when its tables are small, else FFT), ``"blocks"`` or
        ``"fft"``. Both kernels compute the same bins; they differ only by rounding (~1e-12).

    Not thread-safe: feed one encoder from one thread.
    """

    def __init__(self, settings: EncoderSettings, *, method: str = "auto") -> None:
        if not isinstance(settings, EncoderSettings):
            raise TypeError(f"settings must be EncoderSettings, got {type(settings).__name__}")
        if method not in METHODS:
            raise ValueError(f"method = {method!r} is not one of {list(METHODS)}")
        if method == "auto":
            fits = math.gcd(settings.window_samples, settings.hop_samples) >= _MIN_BLOCK_SAMPLES \
                and _BlockKernel.table_bytes(settings) <= _MAX_BLOCK_TABLE_BYTES
            method = "blocks" if fits else "fft"
        self.settings = settings
        self.method = method
        self._hop = settings.hop_samples
        self._n = settings.window_samples
        self._first_end = settings.first_frame_end_sample
        self._scale = _density_scale(settings, periodic_hann(self._n))
        if method == "blocks":
            self._blocks = _BlockKernel(settings, self._scale)
        else:
            self._fft = _FftKernel(settings)
        self.nonfinite_samples = 0  # NaN/Inf samples replaced by zeros
        self._stream = _Stream(self)

    # ------------------------------------------------------------------ public API

    @property
    def samples_seen(self) -> int:
        """Samples fed since construction or the last :meth:`reset`."""
        return self._stream.samples_seen

    def reset(self) -> None:
        """Forget all audio: the next sample is sample 0 again."""
        self._stream = _Stream(self)

    def feed(self, samples: np.ndarray) -> list[np.ndarray]:
        """Append ``samples``; return the float32 ``(n_bins,)`` frames they complete."""
        return [f.psd for f in self.feed_indexed(samples)]

    def feed_indexed(self, samples: np.ndarray) -> list[EncodedFrame]:
        """Like :meth:`feed`, with each frame's exclusive end sample."""
        return self._feed(self._stream, self._as_signal(samples))

    def encode_signal(self, signal: np.ndarray) -> np.ndarray:
        """All frames of ``signal`` from its sample 0, ``(n_frames, n_bins)`` float32.

        Identical to feeding ``signal`` to a fresh encoder in any chunks; leaves this
        encoder's streaming state alone.
        """
        frames = self._feed(_Stream(self), self._as_signal(signal))
        if not frames:
            return np.zeros((0, self.settings.n_bins), dtype=np.float32)
        return np.stack([f.psd for f in frames])

    # ------------------------------------------------------------------ internals

    def _as_signal(self, samples: np.ndarray) -> np.ndarray:
        x = np.asarray(samples)
        if x.ndim != 1:
            raise ValueError(f"samples must be a 1-D mono signal, got shape {x.shape}")
        if x.dtype.kind not in "fiu":
            raise ValueError(f"samples must be numeric, got dtype {x.dtype}")
        if x.dtype.kind != "f":
            x = x.astype(np.float64)  # float32/float64 stay as they are: widening is exact later
        energy = float(x.dot(x)) if x.size else 0.0  # one BLAS call; far cheaper than np.sum here
        if energy - energy != 0.0:  # NaN or Inf somewhere (or an overflow: then nothing changes)
            bad = ~np.isfinite(x)
            self.nonfinite_samples += int(bad.sum())
            x = np.where(bad, 0.0, x)
        return x

    def _feed(self, st: _Stream, x: np.ndarray) -> list[EncodedFrame]:
        if self.method == "blocks":
            return self._feed_blocks(st, x)
        return self._feed_fft(st, x)

    def _feed_blocks(self, st: _Stream, x: np.ndarray) -> list[EncodedFrame]:
        kernel = self._blocks
        b = kernel.block
        out: list[EncodedFrame] = []
        pos = 0
        n = x.size
        while pos < n:
            if st.pending_fill or n - pos < b:
                take = min(b - st.pending_fill, n - pos)
                st.pending[st.pending_fill:st.pending_fill + take] = x[pos:pos + take]
                st.pending_fill += take
                pos += take
                if st.pending_fill < b:
                    break
                block = st.pending
                st.pending_fill = 0
            else:
                block = x[pos:pos + b]
                pos += b
            kernel.consume_block(st.block_state, st.blocks_done, block)
            st.blocks_done += 1
            end = st.blocks_done * b
            if end >= self._first_end and end % self._hop == 0:
                out.append(EncodedFrame(end, normalise_frame(kernel.density(st.block_state, st.blocks_done))))
        st.samples_seen = st.blocks_done * b + st.pending_fill
        return out

    def _feed_fft(self, st: _Stream, x: np.ndarray) -> list[EncodedFrame]:
        kernel = self._fft
        n_win = self._n
        out: list[EncodedFrame] = []
        pos = 0
        n = x.size
        while pos < n:
            seen = st.samples_seen
            next_end = max(self._first_end, (seen // self._hop + 1) * self._hop)
            take = min(n - pos, next_end - seen)
            self._ring_write(st.history, seen % n_win, x[pos:pos + take])
            pos += take
            st.samples_seen += take
            if st.samples_seen == next_end:
                start = st.samples_seen % n_win  # oldest sample of the window in the ring
                seg = np.concatenate((st.history[start:], st.history[:start])) if start else st.history
                out.append(EncodedFrame(next_end, normalise_frame(kernel.power_of_segment(seg) * self._scale)))
        return out

    @staticmethod
    def _ring_write(ring: np.ndarray, at: int, data: np.ndarray) -> None:
        size = ring.size
        while data.size:
            take = min(size - at, data.size)
            ring[at:at + take] = data[:take]
            data = data[take:]
            at = 0
