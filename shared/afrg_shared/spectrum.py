"""The tool's rotation peak in a PSD frame: one implementation for the estimator's baseline and
confidence checks and for the controller's stall channel (plain numpy, no Zenoh)."""

from __future__ import annotations

import numpy as np


def peak_frequencies(frames: np.ndarray, f_start_hz: float, df_hz: float, subbin: bool = True) -> np.ndarray:
    """Dominant-bin frequency (Hz) of each frame of ``(N, F)``, with parabolic sub-bin
    interpolation on log power where the bin is a proper interior maximum."""
    p = np.asarray(frames, dtype=np.float64)
    n, f = p.shape
    k = np.argmax(p, axis=1)
    offset = np.zeros(n)
    inner = (k > 0) & (k < f - 1)
    if subbin and inner.any():
        rows = np.flatnonzero(inner)
        kk = k[rows]
        a, b, c = (np.log(p[rows, kk + d] + 1e-6) for d in (-1, 0, 1))
        denom = a - 2.0 * b + c
        ok = denom < 0
        off = np.zeros(rows.size)
        off[ok] = np.clip(0.5 * (a[ok] - c[ok]) / denom[ok], -0.5, 0.5)
        offset[rows] = off
    return f_start_hz + (k + offset) * df_hz


def peak_frequency(psd: np.ndarray, f_start_hz: float, df_hz: float, subbin: bool = True) -> float:
    """:func:`peak_frequencies` of one frame."""
    return float(peak_frequencies(np.asarray(psd)[None, :], f_start_hz, df_hz, subbin)[0])


def peak_to_floor(psd: np.ndarray) -> float:
    """``max / median`` of one frame (how dominant its peak is; 1.0 for a constant frame)."""
    p = np.asarray(psd, dtype=np.float64)
    top = float(p.max()) if p.size else 0.0
    if p.size == 0 or not top - float(p.min()) > 1e-9:
        return 1.0
    return top / max(float(np.median(p)), 1e-6 * top)


__all__ = ["peak_frequencies", "peak_frequency", "peak_to_floor"]
