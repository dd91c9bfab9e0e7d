"""Job requests -> validated plans of grinding passes.

A job is a list of passes; each pass is transit (at the safe height) -> approach -> contact ->
grind -> retract at one place of the edge. Edge coordinates are metres from the edge start
(``CellGeometry.workpiece_start_x_m``) along +x.

* ``fixed-point``: one pass at ``points_m[0]`` (default ``controller.default_point_m``), in
  contact for ``duration_s``;
* ``line``: one pass from ``points_m[0]`` (same default) over ``length_m`` at
  ``feed_rate_m_s``;
* ``trials``: ``repetitions`` rounds over ``points_m``, ``duration_s`` in contact at each.

``target_force_n = 0`` asks for the configured ``controller.target_force_n``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afrg_shared.messages import JobRequest

from .config import ControllerSettings

MAX_FEED_RATE_M_S = 0.05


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


def plan_job(request: JobRequest, settings: ControllerSettings, job_id: str) -> JobPlan:
    """Validate ``request`` against the cell and the safety limits; raise :class:`JobRefused`."""
    s = settings
    g = s.geometry
    f = request.target_force_n
    if f == 0.0:  # "no target given": the cell's configured default
        f = s.target_force_n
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
