"""Job requests -> validated plans of grinding passes.

A job is a list of passes; each pass is transit (at the safe height) -> approach -> contact ->
grind -> retract at one place of the edge. Edge coordinates are metres from the edge start
(``CellGeometry.workpiece_start_x_m``) along +x.

* ``fixed-point``: one pass at ``points_m[0]`` (default ``controller.default_point_m``), in
  contact for ``duration_s``;
* ``line``: one pass from ``points_m[0]`` (same default) over ``length_m`` at
  ``feed_rate_m_s``;
* ``trials``: ``repetitions`` rounds over ``points_m``, ``duration_s`` in contact at each;
* ``calibrate``: the few-shot calibration protocol (:func:`calibration_passes`): ramped and
  stepped fixed-point passes from ``CALIBRATION_LOW_N`` up to ``target_force_n`` (0: up to
  ``CALIBRATION_HIGH_N``), ``duration_s`` in contact in all, spread over ``points_m`` (default:
  the whole edge). Each pass has its own target; run it under F/T feedback and record it
  (``afrg dataset record``) for ``afrg calibrate`` (docs/estimator.md, "Calibration").

``target_force_n = 0`` asks for the configured ``controller.target_force_n`` (``calibrate``:
``CALIBRATION_HIGH_N``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afrg_shared.messages import JobRequest

from .config import ControllerSettings

MAX_FEED_RATE_M_S = 0.05
#: The calibration protocol's force range (issue 16: 1-7 N) and its share of ramped contact time.
CALIBRATION_LOW_N = 1.0
CALIBRATION_HIGH_N = 7.0
CALIBRATION_RAMP_PASSES = 2
CALIBRATION_STEP_PASSES = 6
CALIBRATION_RAMP_SHARE = 0.5
#: A ramped calibration pass ramps over this share of its contact time, then holds the top force.
CALIBRATION_RAMP_FRACTION = 0.9
#: Default calibration points keep this far from the edge's ends (as the dataset collection does).
CALIBRATION_EDGE_MARGIN_M = 0.004


class JobRefused(ValueError):
    """A job request the controller will not run; the message is the reason given back."""


@dataclass(frozen=True)
class Pass:
    """One visit of the edge: grind from ``start_m`` to ``end_m`` (edge coordinates)."""

    start_m: float
    end_m: float
    feed_rate_m_s: float  # 0 for a fixed point
    contact_s: float  # fixed point: time in contact; line: 0 (ends when the line is done)
    label: str
    target_force_n: float = math.nan  # NaN: the job's target (calibrate: each pass its own)
    ramp_s: float = math.nan  # NaN: the job's ramp

    @property
    def grind_s(self) -> float:
        if self.feed_rate_m_s > 0.0:
            return (self.end_m - self.start_m) / self.feed_rate_m_s
        return self.contact_s


@dataclass(frozen=True)
class JobPlan:
    job_id: str
    kind: str
    target_force_n: float
    passes: tuple[Pass, ...]
    ramp_s: float = 0.0  # > 0: the target ramps up from contact over this long (every pass)

    @property
    def total_grind_s(self) -> float:
        return sum(p.grind_s for p in self.passes)

    def target_of(self, p: Pass) -> float:
        """The force target of pass ``p`` (N): its own, else the job's."""
        return self.target_force_n if math.isnan(p.target_force_n) else p.target_force_n

    def ramp_of(self, p: Pass) -> float:
        """The ramp of pass ``p`` (s): its own, else the job's."""
        return self.ramp_s if math.isnan(p.ramp_s) else p.ramp_s


def calibration_passes(high_n: float, contact_s: float, points_m) -> tuple[Pass, ...]:
    """The calibration protocol: ``CALIBRATION_RAMP_PASSES`` passes ramping from contact up to
    ``high_n`` (over ``CALIBRATION_RAMP_FRACTION`` of the pass, then holding it), sharing
    ``CALIBRATION_RAMP_SHARE`` of ``contact_s``, and ``CALIBRATION_STEP_PASSES`` passes stepped
    to levels evenly spaced from ``CALIBRATION_LOW_N`` to ``high_n`` sharing the rest; pass ``k``
    grinds at ``points_m[k % len(points_m)]``. Ramps and steps alternate (low steps first), so a
    protocol cut short still spans the range."""
    if not high_n > CALIBRATION_LOW_N:
        raise JobRefused(f"target_force_n = {high_n:g} N: a calibration needs a top force above "
                         f"{CALIBRATION_LOW_N:g} N")
    ramp_s = CALIBRATION_RAMP_SHARE * contact_s / CALIBRATION_RAMP_PASSES
    step_s = (1.0 - CALIBRATION_RAMP_SHARE) * contact_s / CALIBRATION_STEP_PASSES
    levels = np.linspace(CALIBRATION_LOW_N, high_n, CALIBRATION_STEP_PASSES)
    steps = [(float(f), 0.0, step_s, f"calibrate step {f:.2f} N") for f in levels]
    ramps = [(high_n, CALIBRATION_RAMP_FRACTION * ramp_s, ramp_s, f"calibrate ramp to {high_n:g} N")
             for _ in range(CALIBRATION_RAMP_PASSES)]
    order = []
    while steps or ramps:  # steps low first, a ramp after every few steps
        for _ in range(max(1, CALIBRATION_STEP_PASSES // CALIBRATION_RAMP_PASSES)):
            if steps:
                order.append(steps.pop(0))
        if ramps:
            order.append(ramps.pop(0))
    return tuple(Pass(points_m[k % len(points_m)], points_m[k % len(points_m)], 0.0, duration, label,
                      target_force_n=target, ramp_s=ramp)
                 for k, (target, ramp, duration, label) in enumerate(order))


def plan_job(request: JobRequest, settings: ControllerSettings, job_id: str) -> JobPlan:
    """Validate ``request`` against the cell and the safety limits; raise :class:`JobRefused`."""
    s = settings
    g = s.geometry
    f = request.target_force_n
    if f == 0.0:  # "no target given": the cell's configured default
        f = CALIBRATION_HIGH_N if request.job == "calibrate" else s.target_force_n
    if f < 0.0:
        raise JobRefused(f"target_force_n = {f:g} N is negative; a grinding force presses into the work (> 0)")
    if f <= s.contact_threshold_n:
        raise JobRefused(f"target_force_n = {f:g} N is not above the contact threshold "
                         f"{s.contact_threshold_n:g} N")
    max_target = s.force_limit_n - s.force_trip_margin_n
    if f >= max_target:
        raise JobRefused(f"target_force_n = {f:g} N is not below the hard force limit {s.force_limit_n:g} N "
                         f"less its trip margin {s.force_trip_margin_n:g} N (max {max_target:g} N)")

    half_width = 0.5 * g.disc_thickness_m
    lo, hi = half_width, g.workpiece_length_m - half_width

    def check_point(p: float, what: str) -> float:
        if not (lo <= p <= hi):
            raise JobRefused(f"{what} = {p:g} m is not on the edge: points are metres from the edge "
                             f"start and must lie in [{lo:g}, {hi:g}] m")
        return float(p)

    points = None if request.points_m is None else [float(p) for p in np.asarray(request.points_m)]
    if request.job == "fixed-point":
        if points is not None and len(points) > 1:
            raise JobRefused(f"a fixed-point job grinds at one point, got {len(points)}; use job=trials")
        point = check_point(points[0] if points else s.default_point_m, "point")
        if request.duration_s <= 0.0:
            raise JobRefused(f"duration_s = {request.duration_s:g} s must be positive")
        passes = (Pass(point, point, 0.0, request.duration_s, "point 0"),)
    elif request.job == "line":
        if points is not None and len(points) > 1:
            raise JobRefused(f"a line job takes one start point, got {len(points)}")
        start = check_point(points[0] if points else s.default_point_m, "line start")
        v_f, length = request.feed_rate_m_s, request.length_m
        if not (0.0 < v_f <= MAX_FEED_RATE_M_S):
            raise JobRefused(f"feed_rate_m_s = {v_f:g} m/s must be in (0, {MAX_FEED_RATE_M_S:g}]")
        if length <= 0.0:
            raise JobRefused(f"length_m = {length:g} m must be positive")
        if start + length > hi + 1e-12:
            raise JobRefused(f"a line from {start:g} m over {length:g} m leaves the edge, which ends at "
                             f"{hi:g} m")
        passes = (Pass(start, start + length, v_f, 0.0, "line"),)
    elif request.job == "trials":
        if not points:
            raise JobRefused("a trials job needs points_m (metres from the edge start)")
        for i, p in enumerate(points):
            check_point(p, f"points_m[{i}]")
        if request.duration_s <= 0.0:
            raise JobRefused(f"duration_s = {request.duration_s:g} s must be positive")
        passes = tuple(Pass(p, p, 0.0, request.duration_s, f"trial {r}.{i}")
                       for r in range(request.repetitions) for i, p in enumerate(points))
    elif request.job == "calibrate":
        if request.duration_s <= 0.0:
            raise JobRefused(f"duration_s = {request.duration_s:g} s (the calibration's time in contact) "
                             "must be positive")
        if request.ramp_s != 0.0:
            raise JobRefused(f"ramp_s = {request.ramp_s:g} s: a calibration job sets its own ramps; send 0")
        if points:
            spread = [check_point(p, f"points_m[{i}]") for i, p in enumerate(points)]
        else:  # the whole edge, a new place for every pass (no pass grinds into another's groove)
            margin = min(CALIBRATION_EDGE_MARGIN_M, 0.25 * (hi - lo))
            spread = [float(p) for p in np.linspace(lo + margin, hi - margin,
                                                    CALIBRATION_RAMP_PASSES + CALIBRATION_STEP_PASSES)]
        passes = calibration_passes(f, request.duration_s, spread)
    else:  # the codec only admits JOB_KINDS; guard anyway
        raise JobRefused(f"unknown job kind {request.job!r}")
    plan = JobPlan(job_id, request.job, f, passes, request.ramp_s)
    shortest_s = min(p.grind_s for p in passes)
    if request.ramp_s > shortest_s:
        raise JobRefused(f"ramp_s = {request.ramp_s:g} s is longer than a pass grinds ({shortest_s:g} s): "
                         "the force would never reach its target")
    if plan.total_grind_s > s.max_job_duration_s:
        raise JobRefused(f"the job would grind for {plan.total_grind_s:g} s, more than "
                         f"controller.max_job_duration_s = {s.max_job_duration_s:g} s")
    return plan
