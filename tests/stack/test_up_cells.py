"""``afrg up --cells 2``: two simulated cells grinding at once on one shared estimator process;
summary.json holds one summary per cell with a single cell's keys."""

from __future__ import annotations

import math

import pytest

from up_process import run_afrg_up

SUMMARY_FIELDS = ("feedback", "target_force_n", "steady_state_error_n", "force_std_n", "rise_time_s",
                  "overshoot_pct", "max_true_force_n", "estimate_rmse_n", "mean_depth_mm", "realtime_factor",
                  "ticks", "missed_ticks", "job_state", "invalid_messages")


@pytest.mark.timeout(900)
def test_afrg_up_grinds_two_cells_at_once_on_one_estimator(stack_model, tmp_path):
    run = run_afrg_up(tmp_path, "--cells", "2", "--job", "fixed-point", "--duration-s", "3", "--feedback",
                      "acoustic", "--target-force-n", "3", "--model", str(stack_model), "--timeout-s", "600",
                      timeout_s=840.0)
    summary, log, out = run.summary, run.log, run.out
    cells = summary["cells"]
    assert [c["cell"] for c in cells] == ["cell0", "cell1"]
    for cell in cells:
        missing = [k for k in SUMMARY_FIELDS if k not in cell]
        assert not missing, missing
        assert cell["job_state"] == "done" and cell["feedback"] == "acoustic", cell
        assert cell["ticks"] > 300 and cell["missed_ticks"] == 0 and cell["invalid_messages"] == 0
        # acoustic feedback closed the loop on each cell: its estimates tracked its own force
        assert math.isfinite(cell["estimate_rmse_n"]) and cell["estimate_rmse_n"] < 0.5
        assert abs(cell["steady_state_error_n"]) < 0.3
    assert {k: summary[k] for k in SUMMARY_FIELDS} == {k: cells[0][k] for k in SUMMARY_FIELDS}
    assert (out / "report.png").stat().st_size > 0 and (out / "report-cell1.png").stat().st_size > 0
    started = sorted(p.name for p in (out / "logs").iterdir())
    assert [n for n in started if n.startswith("estimator")] == ["estimator-cell0.log"]  # one for both
    assert {"robot_sim-cell0.log", "robot_sim-cell1.log", "controller-cell1.log", "audio-cell1.log"} <= set(started)
    assert "summary of cell1" in log
