"""Contact detection: a noisy force estimate cannot fake a contact in the air."""

from __future__ import annotations

import numpy as np

from afrg_controller.config import ControllerSettings
from afrg_controller.controller import Controller
from afrg_controller.harness import ClosedLoop
from afrg_controller.plant import SpringContactPlant


def test_noise_spikes_above_the_threshold_in_the_air_do_not_switch_to_force_control(make_request):
    rng = np.random.default_rng(5)
    plant = SpringContactPlant(substeps=4)
    # an estimator with 0.4 N noise crosses the 0.5 N threshold often while nothing touches
    loop = ClosedLoop(Controller(ControllerSettings(), 100.0), plant,
                      feedback=lambda obs: obs.truth.fn_true_n + 0.4 * rng.standard_normal())
    loop.request(make_request(job_id="n", duration_s=3.0))
    trace = loop.run(5000)
    assert loop.final_status().state == "done"
    a = trace.arrays()
    first_contact = int(np.flatnonzero(a["phase"] == "contact")[0])
    height_mm = (a["tcp_pos_m"][first_contact, 2] - loop.controller.top_z) * 1e3
    assert height_mm < 0.5  # force control began at the surface, not above it
    assert a["fn_true_n"][np.isin(a["phase"], ["grind"])].mean() > 2.5
