"""Fixtures of the robot_sim tests.

Until the contact-microphone module (``afrg_robot_sim/sound.py``, another engineer's) exists,
a minimal stand-in with the agreed interface is installed so the physics can be tested; tests
of the audio itself skip unless the real module is present.
"""

from __future__ import annotations

import importlib
import math
import sys
import types
from dataclasses import dataclass

import numpy as np
import pytest

try:
    importlib.import_module("afrg_robot_sim.sound")
    REAL_SOUND = True
except ModuleNotFoundError:
    REAL_SOUND = False

    @dataclass(frozen=True)
    class MicrophoneSettings:  # the agreed fields the simulator relies on
        sample_rate_hz: int = 96000
        ambient_noise_db: float = 0.0
        mic_gain_db: float = 0.0

    class ContactMicrophone:
        """Stand-in: a phase-continuous sine at the rotation frequency."""

        def __init__(self, settings: MicrophoneSettings, seed: int) -> None:
            self.fs = settings.sample_rate_hz
            self.phase = 0.0
            self.rng = np.random.default_rng(seed)

        def render(self, omega_rad_s, grinding_power_w, normal_force_n, n_samples):
            k = len(omega_rad_s)
            grid = np.linspace(0.0, 1.0, k)
            w = np.interp((np.arange(n_samples) + 1) / max(n_samples, 1), grid, omega_rad_s)
            phase = self.phase + np.cumsum(w) / self.fs
            self.phase = float(phase[-1]) % (2 * math.pi) if n_samples else self.phase
            out = 0.5 * np.sin(phase) + 0.01 * self.rng.standard_normal(n_samples)
            return out.clip(-1, 1).astype(np.float32)

    stand_in = types.ModuleType("afrg_robot_sim.sound")
    stand_in.MicrophoneSettings = MicrophoneSettings
    stand_in.ContactMicrophone = ContactMicrophone
    sys.modules["afrg_robot_sim.sound"] = stand_in

needs_real_sound = pytest.mark.skipif(not REAL_SOUND, reason="afrg_robot_sim/sound.py not written yet")
