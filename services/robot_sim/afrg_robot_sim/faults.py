"""Faults the simulated cell can inject into a run, for the safety tests (no Zenoh).

Scenario section ``[faults]``: ``kinds`` lists one fault per contact onset of the run (the k-th
time the disc touches the work after at least ``rearm_s`` out of contact gets ``kinds[k]``;
``"none"`` skips one), each starting ``after_contact_s`` after its onset and lasting
``duration_s`` of simulated time (docs/robot_sim.md, "Faults"):

* ``mic_unplugged``: the microphone's samples are zeros (a pulled cable on the preamp input);
* ``clipping``: the microphone's samples are amplified by ``clipping_gain_db`` and clipped at
  full scale (a gain knob turned up, a loose mount hammering the piezo);
* ``stall``: a brake torque of ``stall_brake_torque_ratio`` of the tool's stall torque on the
  spindle (the disc snags on a burr), so the tool slows towards its stall whatever the arm does;
* ``clock_jump``: the audio clock jumps ahead by ``clock_jump_s`` once (a driver resynchronising
  its sample counter): the stream's sample index skips and stays skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afrg_shared.config import ConfigError, setting

FAULT_KINDS = ("none", "mic_unplugged", "clipping", "stall", "clock_jump")


@dataclass(frozen=True)
class FaultSettings:
    """Scenario section ``[faults]``; empty ``kinds``: no fault (the default)."""

    kinds: list[str] = setting(default_factory=list, help=f"one per contact onset, each of {list(FAULT_KINDS)}")
    after_contact_s: float = setting(1.0, lo=0.0, hi=600.0, help="delay from the contact onset to the fault")
    duration_s: float = setting(1.5, lo=0.0, hi=600.0, help="how long the fault lasts (clock_jump: once)")
    rearm_s: float = setting(0.5, lo=0.0, hi=60.0,
                             help="out of contact at least this long before the next contact is a new onset")
    clipping_gain_db: float = setting(40.0, lo=0.0, hi=120.0, help="clipping: gain before the full-scale clip")
    stall_brake_torque_ratio: float = setting(0.6, lo=0.0, hi=2.0,
                                              help="stall: brake torque on the spindle / the tool's stall torque")
    clock_jump_s: float = setting(0.05, lo=0.0, hi=10.0, help="clock_jump: how far the audio clock skips ahead")

    def __post_init__(self) -> None:
        for kind in self.kinds:
            if kind not in FAULT_KINDS:
                raise ConfigError(f"faults.kinds entry {kind!r} is not one of {list(FAULT_KINDS)}")


class FaultSchedule:
    """Which fault is active now, from the contact onsets; the cell applies it."""

    def __init__(self, settings: FaultSettings, sample_rate_hz: int) -> None:
        self.settings = settings
        self._jump_samples = int(round(settings.clock_jump_s * sample_rate_hz))
        self._gain = 10.0 ** (settings.clipping_gain_db / 20.0)
        self.reset()

    def reset(self) -> None:
        self.onsets = 0
        self.active = "none"
        #: samples the audio clock has skipped so far (added to every later start_sample)
        self.sample_offset = 0
        self._last_contact_t = -math.inf
        self._window = None  # (kind, start, end) of the fault of the latest onset

    @property
    def enabled(self) -> bool:
        return bool(self.settings.kinds)

    def update(self, t_s: float, in_contact: bool) -> str:
        """The fault active at ``t_s`` (called once per tick with the tick's contact state)."""
        s = self.settings
        if in_contact:
            if t_s - self._last_contact_t > s.rearm_s:
                if self.onsets < len(s.kinds):
                    start = t_s + s.after_contact_s
                    self._window = (s.kinds[self.onsets], start, start + s.duration_s)
                self.onsets += 1
            self._last_contact_t = t_s
        kind = "none"
        if self._window is not None:
            k, start, end = self._window
            if k == "clock_jump":
                if t_s >= start:
                    self.sample_offset += self._jump_samples
                    self._window = None
                    kind = k
            elif start <= t_s < end:
                kind = k
            elif t_s >= end:
                self._window = None
        self.active = kind
        return kind

    def samples(self, samples: np.ndarray) -> np.ndarray:
        """The microphone's samples of this tick under the active fault."""
        if self.active == "mic_unplugged":
            return np.zeros_like(samples)
        if self.active == "clipping":
            return np.clip(samples * self._gain, -1.0, 1.0).astype(samples.dtype, copy=False)
        return samples


__all__ = ["FAULT_KINDS", "FaultSchedule", "FaultSettings"]
