"""Simulated wrist F/T sensor: samples the contact wrench at its own rate, adds white noise."""

from __future__ import annotations

import numpy as np

from .scenario import FtSensorSettings

_NOISE_BLOCK = 4096


class FtSensor:
    """Sample-and-hold F/T sensor in the flange frame (the sensor sits between flange and tool).

    ``sample(t, force_flange, torque_flange)`` is offered the true wrench at fine instants; the
    sensor keeps a new reading whenever one of its own sample instants ``k / rate_hz`` has been
    reached, so a reading is at most one sensor period old.
    """

    def __init__(self, settings: FtSensorSettings, rng: np.random.Generator) -> None:
        self.period_s = 1.0 / settings.rate_hz
        self._sigma = np.array([settings.force_noise_n] * 3 + [settings.torque_noise_nm] * 3)
        self._rng = rng
        self._range = np.array([settings.force_range_n] * 3 + [settings.torque_range_nm] * 3)
        # below this true force no axis can saturate (torque lever <= 0.5 m), so skip the clip
        self._clip_above_n = 0.5 * min(settings.force_range_n, settings.torque_range_nm / 0.5)
        self._noise = np.empty((0, 6))
        self._next = 0
        self.reset()

    def reset(self) -> None:
        self._k_next = 0  # index of the next sensor sample instant
        self.reading = np.zeros(6)
        self.reading_t = 0.0
        self._sample: tuple[float, float] | None = None

    def _draw(self) -> np.ndarray:
        if self._next >= len(self._noise):
            self._noise = self._rng.standard_normal((_NOISE_BLOCK, 6)) * self._sigma
            self._next = 0
        row = self._noise[self._next].copy()
        self._next += 1
        return row

    def offer(self, t: float, fn: float, ft: float) -> None:
        """The true normal and friction force at time ``t``; kept if a sensor instant is due."""
        if t + 1e-12 < self._k_next * self.period_s:
            return
        # All sensor instants up to t collapse into one reading: the latest one wins.
        self._k_next = int((t + 1e-12) // self.period_s) + 1
        self.reading_t = (self._k_next - 1) * self.period_s
        self._sample = (fn, ft)

    def read(self, wrench_n: np.ndarray, wrench_t: np.ndarray) -> np.ndarray:
        """The latest reading (fx fy fz tx ty tz, flange frame): ``fn * wrench_n + ft * wrench_t``
        (the flange wrenches of unit forces at the TCP) plus noise, saturated at the range."""
        if self._sample is not None:
            fn, ft = self._sample
            self._sample = None
            reading = self._draw()  # a fresh row: noise + the true wrench
            reading += fn * wrench_n
            if ft != 0.0:
                reading += ft * wrench_t
            if fn + abs(ft) > self._clip_above_n:
                np.clip(reading, -self._range, self._range, out=reading)  # the sensor saturates
            self.reading = reading
        return self.reading
