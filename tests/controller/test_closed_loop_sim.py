"""Closed-loop performance against the MuJoCo simulator core (in-process, F/T feedback).

The paper's figures (3 N on AA6061): steady-state error <= 0.05 N, standard deviation <= 0.07 N.
They are evaluated on the simulator's true normal force, because the simulated F/T sensor's own
white noise (sigma ~ 0.07 N) would otherwise dominate the figure; the measured-force figures the
controller reports are printed alongside.
"""

from __future__ import annotations

import numpy as np

from afrg_controller.metrics import force_metrics

TARGET_N = 3.0


def _in_contact(trace):
    a = trace.arrays()
    mask = np.isin(a["phase"], ["contact", "grind"])
    return a, mask


def test_fixed_point_at_3n_on_aa6061_meets_the_paper_figures(sim_loop, make_request, capsys):
    loop = sim_loop(material="aa6061")
    assert loop.request(make_request(job_id="fp", job="fixed-point", target_force_n=TARGET_N,
                                     duration_s=8.0)).state == "approach"
    trace = loop.run(3000)
    final = loop.final_status()
    assert final.state == "done", final.reason
    a, mask = _in_contact(trace)
    t = a["t_s"][mask]
    truth = force_metrics(t - t[0], a["fn_true_n"][mask], TARGET_N, settle_s=1.5)
    with capsys.disabled():
        print(f"\n3 N fixed point, true force: {({k: round(v, 4) for k, v in truth.items()})}")
        print(f"controller result (measured F/T): "
              f"{({k: round(v, 4) for k, v in final.metrics.items() if not k.startswith(('pass', 'feedback'))})}")
    assert truth["steady_state_error_n"] <= 0.05
    assert truth["force_std_n"] <= 0.07
    assert truth["max_force_n"] < 7.0
    for name in ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct"):
        assert name in final.metrics
    assert final.metrics["rise_time_s"] > 0.0
    # the controller's own figure (on the noisy measured force) is in the same range
    assert final.metrics["steady_state_error_n"] <= 0.05


def test_line_job_tracks_the_edge_and_grinds_a_near_linear_depth_profile(sim_loop, make_request, capsys):
    loop = sim_loop(material="aa6061")
    start_m, length_m, v_f = 0.01, 0.04, 0.005
    assert loop.request(make_request(job_id="ln", job="line", target_force_n=TARGET_N, feed_rate_m_s=v_f,
                                     length_m=length_m, points_m=np.array([start_m]))).state == "approach"
    trace = loop.run(5000)
    final = loop.final_status()
    assert final.state == "done", final.reason
    a = trace.arrays()
    grind = a["phase"] == "grind"
    tangent_error = (a["ref_pos_m"][grind] - a["tcp_pos_m"][grind])[:, :2]  # I - S: x and y
    worst_mm = float(np.abs(tangent_error).max() * 1e3)
    # the TCP really travelled the line
    x_edge = a["tcp_pos_m"][grind][:, 0] - loop.controller.edge_x0
    assert x_edge.min() < start_m + 1e-3 and x_edge.max() > start_m + length_m - 1e-3
    # depth profile over the line, away from the dwell at its start and the disc width at its end
    truth = loop.obs.truth
    depth = np.asarray(truth.depth_mm, dtype=float)
    x0 = truth.depth_x0_m
    # ProcessTruth documents depth_x0_m as an edge coordinate; the simulator currently reports
    # the world x of the first cell. Accept both (they differ by the edge start, 0.4 m).
    if x0 > 0.5 * loop.controller.edge_x0:
        x0 -= loop.controller.edge_x0
    x = x0 + truth.depth_dx_m * np.arange(depth.size)
    inner = (x > start_m + 0.008) & (x < start_m + length_m - 0.004)
    coeffs = np.polyfit(x[inner], depth[inner], 1)
    residual = depth[inner] - np.polyval(coeffs, x[inner])
    mean_depth = float(depth[inner].mean())
    with capsys.disabled():
        print(f"\nline: max tracking error along I-S {worst_mm:.4f} mm; depth mean {mean_depth * 1e3:.1f} um, "
              f"linear-fit residual std {residual.std() * 1e3:.2f} um, slope {coeffs[0]:.4f} mm/m")
    assert worst_mm <= 0.5
    assert mean_depth > 0.0
    assert residual.std() <= 0.15 * mean_depth
    assert depth[x > start_m + length_m + 0.004].max() < 0.2 * mean_depth  # nothing ground past the end


def test_500_hz_control_holds_the_force_as_well(sim_loop, make_request):
    loop = sim_loop(material="aa6061", rate_hz=500.0)
    assert loop.request(make_request(job_id="fast", target_force_n=TARGET_N, duration_s=4.0)).state == "approach"
    trace = loop.run(20000)
    assert loop.final_status().state == "done"
    a, mask = _in_contact(trace)
    t = a["t_s"][mask]
    truth = force_metrics(t - t[0], a["fn_true_n"][mask], TARGET_N, settle_s=1.5)
    assert truth["steady_state_error_n"] <= 0.05
    assert truth["force_std_n"] <= 0.07
