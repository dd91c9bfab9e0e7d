"""The grinding process: rotary tool, compliant contact, energy-based removal and disc wear.

Plain numpy, no MuJoCo: it is driven by the TCP position the arm produces. Per sub-step
(:meth:`GrindingProcess.advance`; :meth:`GrindingProcess.advance_period` runs a control period):

* the edge carries a depth profile ``d(x)`` (cells of ``depth_resolution_m``); the current
  surface is ``z_top - d(x)``. The disc's lowest generatrix (a line of length ``w_d`` along the
  edge, at the TCP height) penetrates each cell it covers by ``delta_j = z_surface_j - z_tcp``;
* each covered cell carries ``k_c / n_w * delta_j`` (``n_w`` = cells per disc thickness), with
  Hunt-Crossley damping ``(1 + c * d(delta)/dt)``; ``F_n`` is the sum, ``F_t = mu * F_n``;
* the motor obeys ``J dw/dt = tau_s (1 - w/w_0)(1 + a sin(2 pi f_r t)) - F_t r - tau_c - b w``;
* the friction power ``F_t v_r`` (``v_r = w r``) removes ``F_t v_r dt / u`` of material, given to
  the cells in proportion to their share of the force (uniform across the bar thickness ``h``);
* the same work dulls the disc: ``sharpness *= exp(-dW / W_wear)`` and
  ``mu = mu_worn + (mu_sharp - mu_worn) * sharpness``.
"""

from __future__ import annotations

import math
import numpy as np

from .scenario import Scenario

_MM3_PER_M3 = 1e9



def numpy_sum(values: list) -> float:
    """``float(np.add.reduce(np.array(values)))``, computed on the list, bit for bit.

    numpy sums a contiguous float64 vector pairwise: below 8 items one by one from 0.0; up to
    128 items in eight interleaved partial sums joined as a tree, then the remainder one by one.
    Doing the same in Python on the disc's ~40 cells is several microseconds cheaper than
    numpy's reduction machinery inside the simulation loop (whose code is cold there). Checked
    against numpy at import (:data:`NUMPY_SUM_MATCHES`); longer lists, or a numpy that sums
    differently, are summed by numpy.
    """
    n = len(values)
    if n < 8:
        total = 0.0
        for v in values:
            total += v
        return total
    if n > 128 or not NUMPY_SUM_MATCHES:
        return float(np.add.reduce(np.array(values)))
    m = n - n % 8
    s0, s1, s2, s3, s4, s5, s6, s7 = values[:8]
    for i in range(8, m, 8):
        a0, a1, a2, a3, a4, a5, a6, a7 = values[i:i + 8]
        s0 += a0
        s1 += a1
        s2 += a2
        s3 += a3
        s4 += a4
        s5 += a5
        s6 += a6
        s7 += a7
    total = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
    for v in values[m:]:
        total += v
    return total


def _numpy_sum_matches() -> bool:
    rng = np.random.default_rng(20240601)
    for n in range(1, 129):
        x = rng.random(n) * 10.0 ** rng.uniform(-9.0, 0.0, n)
        if numpy_sum(x.tolist()) != float(np.add.reduce(x)):
            return False  # pragma: no cover - a numpy that sums differently
    return True


NUMPY_SUM_MATCHES = True
NUMPY_SUM_MATCHES = _numpy_sum_matches()


class GrindingProcess:
    """Tool + contact + workpiece + wear state of one run (see the module docstring)."""

    def __init__(self, scenario: Scenario) -> None:
        g = scenario.geometry
        tool = scenario.tool
        mat = scenario.material_settings
        self.geometry = g
        self.radius_m = g.disc_radius_m
        self.half_width_m = 0.5 * g.disc_thickness_m
        self.dx_m = g.depth_resolution_m
        self.n_cells = int(round(g.workpiece_length_m / self.dx_m))
        #: world x of the centre of depth cell 0
        self.x0_m = g.workpiece_start_x_m + 0.5 * self.dx_m
        self.top_z_m = g.workpiece_top_z_m
        self.y_m = g.workpiece_y_m
        self.half_thickness_m = 0.5 * g.workpiece_thickness_m
        self.cells_per_width = g.disc_thickness_m / self.dx_m
        self.k_cell_n_m = scenario.contact.stiffness_n_m / self.cells_per_width
        self.damping_s_m = scenario.contact.damping_s_m

        self.w0 = tool.no_load_speed_rad_s
        self.tau_s = tool.stall_torque_nm
        self.inertia = tool.rotor_inertia_kg_m2
        self.tau_c = tool.coulomb_friction_nm
        self.b = tool.viscous_friction_nm_s_rad
        self.ripple = tool.ripple_fraction
        self.ripple_w = 2.0 * math.pi * tool.ripple_frequency_hz

        # volume per cell is dx * h * depth: removal volume -> depth increment factor
        self.depth_per_volume_m = 1.0 / (self.dx_m * g.workpiece_thickness_m)
        self.u_j_m3 = mat.specific_energy_j_mm3 * _MM3_PER_M3
        self.mu_sharp = mat.mu_sharp
        self.mu_worn = mat.mu_worn
        self.wear_work_j = mat.wear_work_j
        self._initial_sharpness = scenario.disc_sharpness
        self._running = tool.running_at_start
        self._speed_slope = self.tau_s / self.w0 + self.b
        # memos of _window and _lateral_lift (NaN: none yet; both are pure functions of x, y)
        self._last_window_x, self._last_window = math.nan, (0, 0)
        self._last_lift_y, self._last_lift = math.nan, None
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        self.depth_m = np.zeros(self.n_cells)
        self._depth_shared = False  # depth_m was handed out by share_depth(): copy before writing
        self.sharpness = float(self._initial_sharpness)
        self.omega = self.no_load_speed() if self._running else 0.0
        self.fn = 0.0
        self.ft = 0.0
        self.power_w = 0.0
        self.friction_work_j = 0.0
        self.removed_volume_m3 = 0.0
        self.in_contact = False
        self._pen_total = 0.0

    @property
    def mu(self) -> float:
        return self.mu_worn + (self.mu_sharp - self.mu_worn) * self.sharpness

    def no_load_speed(self) -> float:
        """Steady speed without load: tau_s (1 - w/w0) = tau_c + b w."""
        return max(0.0, (self.tau_s - self.tau_c) / (self.tau_s / self.w0 + self.b))

    def steady_speed(self, load_torque_nm: float) -> float:
        """Steady speed of the motor curve under ``load_torque_nm`` at the disc (no ripple)."""
        return max(0.0, (self.tau_s - self.tau_c - load_torque_nm) / (self.tau_s / self.w0 + self.b))

    # ------------------------------------------------------------------ stepping

    def _window(self, x: float) -> tuple[int, int]:
        """Depth cells covered by a disc centred at edge coordinate ``x`` (may be empty)."""
        if x == self._last_window_x:  # a period's start is the last period's end
            return self._last_window
        lo = math.ceil((x - self.half_width_m - self.x0_m) / self.dx_m - 1e-9)
        hi = math.floor((x + self.half_width_m - self.x0_m) / self.dx_m + 1e-9) + 1
        window = max(lo, 0), min(hi, self.n_cells)
        self._last_window_x, self._last_window = x, window
        return window

    def _lateral_lift(self, y: float) -> float | None:
        """Height of the disc periphery above its lowest point where it meets the bar
        (0 over the bar; the disc is a circle across it), or None if it misses the bar."""
        if y == self._last_lift_y:  # a period's start is the last period's end
            return self._last_lift
        lift = self._compute_lateral_lift(y)
        self._last_lift_y, self._last_lift = y, lift
        return lift

    def _compute_lateral_lift(self, y: float) -> float | None:
        dy = abs(y - self.y_m) - self.half_thickness_m
        if dy <= 0.0:
            return 0.0
        if dy >= self.radius_m:
            return None
        return self.radius_m - math.sqrt(self.radius_m * self.radius_m - dy * dy)

    def _contact(self, x: float, y: float, z: float, z_rate: float) -> tuple[float, slice, np.ndarray | None]:
        """Normal force and per-cell penetrations for the disc bottom at (x, y, z)."""
        lift = self._lateral_lift(y)
        if lift is None:
            return 0.0, slice(0, 0), None
        z += lift
        if z >= self.top_z_m:  # above the unground edge: nothing can touch
            return 0.0, slice(0, 0), None
        lo, hi = self._window(x)
        if hi <= lo:
            return 0.0, slice(0, 0), None
        cells = slice(lo, hi)
        pen = (self.top_z_m - z) - self.depth_m[cells]
        if pen.min() < 0.0:
            np.maximum(pen, 0.0, out=pen)
        total = float(pen.sum())
        if total <= 0.0:
            return 0.0, cells, None
        damping = max(0.0, 1.0 + self.damping_s_m * z_rate)  # z_rate: penetration speed from the arm
        self._pen_total = total
        return self.k_cell_n_m * damping * total, cells, pen

    def _tool(self, t0: float, dt: float, ft: float) -> float:
        """Integrate the motor over [t0, t0 + dt] under friction force ``ft``; return the mean
        rim speed. Linear part semi-implicitly (stable for any dt), ripple exactly."""
        w = self.omega
        rw = self.ripple_w
        ripple_int = (self.ripple * (math.cos(rw * t0) - math.cos(rw * (t0 + dt))) / rw) if rw > 0 else 0.0
        motor_avg = self.tau_s * (1.0 - w / self.w0)
        if motor_avg < 0.0:
            motor_avg = 0.0  # a universal motor does not brake above its no-load speed
        drive = self.tau_s - ft * self.radius_m - (self.tau_c if w > 0.0 else 0.0)
        w_new = (self.inertia * w + dt * drive + motor_avg * ripple_int) / (self.inertia + dt * self._speed_slope)
        if w_new < 0.0:
            w_new = 0.0  # stalled: friction holds the disc
        self.omega = w_new
        return 0.5 * (w + w_new) * self.radius_m

    def _wear(self, work: float) -> None:
        self.friction_work_j += work
        self.sharpness *= math.exp(-work / self.wear_work_j)

    def advance(self, t0: float, dt: float, x: float, y: float, z: float, z_rate: float) -> None:
        """Advance by ``dt`` to the TCP position ``(x, y, z)``, moving at ``z_rate`` (m/s) in z.

        Contact is evaluated at the end of the step (implicit in position); the motor speed is
        integrated with the load of that contact.
        """
        fn, cells, pen = self._contact(x, y, z, -z_rate)
        ft = self.mu * fn
        v_r = self._tool(t0, dt, ft)
        power = ft * v_r
        if pen is not None and power > 0.0:
            work = power * dt
            volume = work / self.u_j_m3
            # Share the removed volume among the cells by their share of the force.
            pen *= volume * self.depth_per_volume_m / self._pen_total
            if self._depth_shared:
                self._own_depth()
            self.depth_m[cells] += pen
            self.removed_volume_m3 += volume
            self._wear(work)
        self.fn = fn
        self.ft = ft
        self.power_w = power
        self.in_contact = fn > 0.0

    def advance_period(self, t0: float, dt: float, n: int, start: tuple[float, float, float],
                       end: tuple[float, float, float], omega: list, power: list,
                       fn_out: list, ft_out: list) -> None:
        """``n`` sub-steps of ``dt`` while the TCP moves straight from ``start`` to ``end``.

        Fills ``omega``, ``power``, ``fn_out`` (n + 1 rows: now, then each sub-step's end) and
        ``ft_out`` (n rows); lists or arrays. Same result as :meth:`advance` per sub-step; when
        the disc covers the same cells for the whole period and every covered cell stays in
        contact (the usual case while grinding), the cells' updates are composed into one affine
        map instead of touching the profile every sub-step.
        """
        x0, y0, z0 = start
        x1, y1, z1 = end
        z_rate = (z1 - z0) / (n * dt)
        omega[0], power[0], fn_out[0] = self.omega, self.power_w, self.fn
        # start before end: the memos of _lateral_lift and _window hold the last period's end
        lift_start = self._lateral_lift(y0)
        lift = self._lateral_lift(y1)
        if lift is not None and lift_start == lift and min(z0, z1) + lift < self.top_z_m:
            window_start = self._window(x0)
            lo, hi = self._window(x1)
            if hi > lo and window_start == (lo, hi) and self._advance_in_full_contact(
                    t0, dt, n, z0 + lift, z1 + lift, z_rate, lo, hi, omega, power, fn_out, ft_out):
                return
        for k in range(1, n + 1):
            f = k / n
            self.advance(t0 + (k - 1) * dt, dt, x0 + (x1 - x0) * f, y0 + (y1 - y0) * f,
                         z0 + (z1 - z0) * f, z_rate)
            omega[k], power[k], fn_out[k] = self.omega, self.power_w, self.fn
            ft_out[k - 1] = self.ft

    def _advance_in_full_contact(self, t0, dt, n, z0, z1, z_rate, lo, hi, omega, power, fn_out, ft_out) -> bool:
        # The sub-step loop of advance() with _tool() and _wear() written out on local floats
        # (same operations in the same order): this runs on every tick of a grinding run.
        if self._depth_shared:
            self._own_depth()
        window = self.depth_m[lo:hi]
        m = hi - lo
        cells = window.tolist()  # ~40 floats: Python beats numpy's per-call cost (same bits)
        depth_sum = numpy_sum(cells)
        depth_max = max(cells)
        damping = max(0.0, 1.0 - self.damping_s_m * z_rate)
        k_cell = self.k_cell_n_m * damping
        top = self.top_z_m
        mu_worn, mu_span = self.mu_worn, self.mu_sharp - self.mu_worn
        w = self.omega
        sharpness, work_total, removed = self.sharpness, self.friction_work_j, self.removed_volume_m3
        tau_s, w0, inertia, radius = self.tau_s, self.w0, self.inertia, self.radius_m
        tau_c, slope, rw, ripple = self.tau_c, self._speed_slope, self.ripple_w, self.ripple
        u, depth_per_volume, wear_work = self.u_j_m3, self.depth_per_volume_m, self.wear_work_j
        cos, exp = math.cos, math.exp
        alpha, beta = 1.0, 0.0  # d_j -> alpha * d_j + beta over the period
        lowest_surface_reach = math.inf
        fn = ft = pw = 0.0
        dz = z1 - z0
        w_den = inertia + dt * slope  # (loop invariants: the same values as computed inside)
        for k in range(1, n + 1):
            reach = top - (z0 + dz * (k / n))  # depth the disc bottom reaches
            total = m * reach - depth_sum  # sum of penetrations if every cell is in contact
            if total <= 0.0:
                return False  # nothing was written back: the caller redoes the period cell by cell
            if reach < lowest_surface_reach:
                lowest_surface_reach = reach
            fn = k_cell * total
            ft = (mu_worn + mu_span * sharpness) * fn
            # motor: as _tool()
            ts = t0 + (k - 1) * dt
            ripple_int = (ripple * (cos(rw * ts) - cos(rw * (ts + dt))) / rw) if rw > 0 else 0.0
            motor_avg = tau_s * (1.0 - w / w0)
            if motor_avg < 0.0:
                motor_avg = 0.0
            drive = tau_s - ft * radius - (tau_c if w > 0.0 else 0.0)
            w_new = (inertia * w + dt * drive + motor_avg * ripple_int) / w_den
            if w_new < 0.0:
                w_new = 0.0
            v_r = 0.5 * (w + w_new) * radius
            w = w_new
            pw = ft * v_r
            work = pw * dt
            volume = work / u
            c = volume * depth_per_volume / total
            alpha *= 1.0 - c
            beta = beta * (1.0 - c) + c * reach
            depth_sum += volume * depth_per_volume
            removed += volume
            # wear: as _wear()
            work_total += work
            sharpness *= exp(-work / wear_work)
            omega[k], power[k], fn_out[k] = w, pw, fn
            ft_out[k - 1] = ft
        # Cells only deepen during the period, so if the deepest one is still reached at
        # the end, every cell was in contact at every sub-step and the result is exact.
        if alpha * depth_max + beta > lowest_surface_reach:
            return False
        window *= alpha
        window += beta
        self.omega, self.sharpness, self.friction_work_j, self.removed_volume_m3 = w, sharpness, work_total, removed
        self.fn, self.ft, self.power_w, self.in_contact = fn, ft, pw, True
        return True

    # ------------------------------------------------------------------ views

    def share_depth(self) -> np.ndarray:
        """The depth profile now (m per cell), as an array the process will not write to again.

        Copy-on-write: the next change to the profile first moves the process to a copy, so a
        snapshot costs nothing while the profile is unchanged (out of contact) and one copy per
        period while grinding. The caller must not write to the array either.
        """
        self._depth_shared = True
        return self.depth_m

    def _own_depth(self) -> None:
        self.depth_m = self.depth_m.copy()
        self._depth_shared = False

    @property
    def removed_volume_mm3(self) -> float:
        return self.removed_volume_m3 * _MM3_PER_M3

    def cell_x(self) -> np.ndarray:
        """World x of every depth cell's centre."""
        return self.x0_m + self.dx_m * np.arange(self.n_cells)
