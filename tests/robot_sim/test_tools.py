"""The benchmark and the render run and report what they measured."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from afrg_robot_sim import bench


def test_bench_sim_reports_realtime_factors_as_json(capsys):
    assert bench.main(["--seconds", "0.3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "sim" and out["machine"]["cores"] >= 1
    assert out["realtime_factor_step"] > 0 and out["us_per_tick_microphone"] > 0
    assert out["realtime_factor_step_cpu"] > 0 and out["p50_us_per_tick_step"] > 0
    assert out["contact_force_n"][0] > 1.0  # it measured the cell in contact
    parts = out["us_per_tick_breakdown"]
    assert all(parts[name] > 0 for name in ("mujoco", "process", "microphone"))
    assert sum(parts[name] for name in ("mujoco", "process", "microphone", "glue")) == pytest.approx(parts["total"])


def test_bench_sim_breakdown_leaves_the_cell_unwrapped():
    from afrg_robot_sim import cell as cell_module
    from afrg_robot_sim.cell import Scenario, SimulatedCell

    cell = SimulatedCell(Scenario(), control_rate_hz=100.0)
    mujoco_before = cell_module.mujoco
    bench._breakdown(cell, 3)
    assert cell_module.mujoco is mujoco_before
    assert "advance_period" not in vars(cell.process) and "render" not in vars(cell.microphone)


def test_offscreen_render_writes_a_png_of_the_cell(tmp_path):
    render = pytest.importorskip("afrg_robot_sim.render")
    try:
        path = render.render_cell_png(tmp_path / "cell.png", width=320, height=240, grind_s=0.1)
    except Exception as exc:  # no EGL/OSMesa on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    pixels = np.asarray(Image.open(path))
    assert pixels.shape[:2] == (240, 320)
    assert pixels.std() > 5  # not a blank frame
