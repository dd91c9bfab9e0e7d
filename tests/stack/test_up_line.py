"""``afrg up`` on a line, scored against the true force: under a 5 % mains sag (README "Free-speed
reference") and on the nominal cell (README "Results", the `afrg up` summary).

The shipped model was trained on the nominal cell. With the mains 5 % low the tool runs slower at
every load, and the acoustic loop reads that as force: it holds the true force well below the
target and reports "done". Encoding the PSD relative to the free-running speed measured in the
air before the pass (``--free-speed``) brings it back. Both runs are the README's command with a
shorter line (30 mm at 2 mm/s).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for


def _run_up(tmp_path, stack_model, name: str, *extra: str, supply_voltage_ratio: float) -> tuple[int, str, Path]:
    """``afrg up`` on a 30 mm line as its own process: (exit code, output, out directory)."""
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text('material = "aa6061"\nambient_noise_db = 85.0\nseed = 1\n'
                        f'supply_voltage_ratio = {supply_voltage_ratio}\n')
    out = tmp_path / name
    up = ManagedProcess(f"afrg-up-{name}", afrg_argv(
        "up", "--scenario", str(scenario), "--length-m", "0.03", "--model", str(stack_model),
        "--router-listen", f"tcp/127.0.0.1:{free_port()}", "--out", str(out), "--timeout-s", "400", *extra,
    ), log_dir=tmp_path / f"logs-{name}")
    try:
        assert wait_for(lambda: not up.alive(), 540.0, 0.5), f"afrg up did not finish:\n{up.output()[-3000:]}"
        return up.popen.returncode, up.output(), out
    finally:
        up.stop()


def _up(tmp_path, stack_model, name: str, *extra: str, supply_voltage_ratio: float = 0.95) -> dict:
    code, output, out = _run_up(tmp_path, stack_model, name, *extra, supply_voltage_ratio=supply_voltage_ratio)
    assert code == 0, output[-3000:]
    return json.loads((out / "summary.json").read_text())


@pytest.mark.timeout(1200)
def test_the_free_speed_reference_holds_the_true_force_under_a_mains_sag(stack_model, tmp_path):
    plain = _up(tmp_path, stack_model, "plain")
    referenced = _up(tmp_path, stack_model, "referenced", "--free-speed")
    print(json.dumps({k: {m: round(s[m], 3) for m in ("true_steady_state_error_n", "true_force_std_n",
                                                       "estimate_rmse_n")}
                      for k, s in (("plain", plain), ("referenced", referenced))}))
    assert plain["job_state"] == referenced["job_state"] == "done"
    assert plain["true_steady_state_error_n"] > 0.4  # README: 0.83 N (the 60 mm line)
    assert referenced["true_steady_state_error_n"] <= 0.10  # README: 0.039 N; the target 0.10 N
    assert referenced["true_force_std_n"] <= 0.07


@pytest.mark.timeout(600)
def test_the_readme_afrg_up_figures_hold_on_the_nominal_cell(stack_model, tmp_path):
    """README, Results: `afrg up` (acoustic, 3 N, 60 mm line) gives SSE 0.010 N, std 0.051 N and
    estimate RMSE 0.098 N against the F/T, 0.010 N against the true force. On the 30 mm line,
    with margins: SSE <= 0.05 N (the paper's figure), std <= 0.07 N (the paper's), RMSE <= 2x (the
    contact transient weighs twice as much on half the line: 0.128 N here on 2026-12-17). Rise
    time (10 % to a held 90 %, afrg_shared.metrics) on the true force: README 0.66 s in lock-step,
    held within 0.35-1.0 s (the touch-down spike no longer decides it)."""
    s = _up(tmp_path, stack_model, "nominal", supply_voltage_ratio=1.0)
    print(json.dumps({k: round(s[k], 3) for k in ("steady_state_error_n", "force_std_n", "estimate_rmse_n",
                                                   "true_steady_state_error_n", "true_force_std_n",
                                                   "rise_time_s", "true_rise_time_s")}))
    assert 0.35 <= s["true_rise_time_s"] <= 1.0
    assert s["job_state"] == "done"
    assert s["steady_state_error_n"] <= 0.05 and s["true_steady_state_error_n"] <= 0.05
    assert s["force_std_n"] <= 0.07
    assert s["estimate_rmse_n"] <= 2.0 * 0.098


@pytest.mark.timeout(900)
def test_a_fast_tool_is_refused_for_low_confidence_and_runs_with_the_free_speed_reference(stack_model, tmp_path):
    """README, "Confidence": mains +3 % puts the free-running pitch above the shipped model's
    training range; the job is refused with the estimator's reason, and runs with --free-speed."""
    code, output, _ = _run_up(tmp_path, stack_model, "fast", supply_voltage_ratio=1.03)
    assert code != 0
    assert "its source marks it invalid: peak" in output and "outside the" in output, output[-3000:]
    referenced = _up(tmp_path, stack_model, "fast-referenced", "--free-speed", supply_voltage_ratio=1.03)
    assert referenced["job_state"] == "done"
    assert referenced["true_steady_state_error_n"] <= 0.10  # README: 0.013 N
