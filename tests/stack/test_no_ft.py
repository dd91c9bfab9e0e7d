"""A cell without F/T sensor on the stack (issue 17 item 1): ``afrg up --no-ft`` grinds with
acoustic feedback and scores against the true force; the F/T-only paths (``--feedback ft``,
``afrg dataset collect``, an in-process or stack run with F/T feedback) refuse such a cell with
an error naming the field.

The system test runs ``afrg up --no-ft`` as a user does (a separate process, every service its
own process, a short fixed-point job), as tests/stack/test_up.py does for the cell with F/T.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from afrg_shared.config import ConfigError
from afrg_shared.messages import JobStatus
from up_process import run_afrg_up
from afrg_stack import collect as collect_mod
from afrg_stack import up
from afrg_stack.cellrun import CellRunSpec, check_ft_feedback, run_in_process
from afrg_stack.recorder import RunTrace, summarize

NO_FT_SCENARIO = 'material = "aa6061"\n[ft_sensor]\nenabled = false\n'


@pytest.fixture
def no_ft_scenario(tmp_path) -> Path:
    path = tmp_path / "no_ft.toml"
    path.write_text(NO_FT_SCENARIO)
    return path


# ------------------------------------------------------------------ refusals


def test_no_ft_with_ft_feedback_is_refused():
    with pytest.raises(ConfigError, match=r"--no-ft.*--feedback ft"):
        up.UpOptions(feedback="ft", no_ft=True)
    with pytest.raises(ConfigError, match=r"--no-ft.*--feedback ft"):
        up._run(["--no-ft", "--feedback", "ft"])  # refused before anything starts
    up.UpOptions(feedback="acoustic", no_ft=True)
    up.UpOptions(feedback="baseline", no_ft=True)


def test_a_scenario_without_ft_is_refused_with_ft_feedback_and_implies_no_ft(no_ft_scenario):
    with pytest.raises(ConfigError, match="ft_sensor.enabled = false"):
        up.with_scenario_ft(up.UpOptions(feedback="ft", scenario=str(no_ft_scenario)))
    assert up.with_scenario_ft(up.UpOptions(feedback="acoustic", scenario=str(no_ft_scenario))).no_ft
    assert not up.with_scenario_ft(up.UpOptions(feedback="ft")).no_ft


def test_no_ft_switches_the_simulated_sensor_off():
    argv = up.service_argv("robot_sim", up.UpOptions(no_ft=True), "tcp/127.0.0.1:7447")
    assert "robot_sim.scenario.ft_sensor.enabled=false" in argv
    assert "robot_sim.scenario.ft_sensor.enabled=false" not in up.service_argv(
        "robot_sim", up.UpOptions(), "tcp/127.0.0.1:7447")


def test_collect_refuses_a_scenario_without_ft_naming_the_field(no_ft_scenario, tmp_path, capsys):
    out = tmp_path / "dataset"
    with pytest.raises(collect_mod.CollectError, match=r"ft_sensor.enabled = false"):
        collect_mod.collect(out, collect_mod.CollectSettings(total_s=20.0), scenario_path=no_ft_scenario,
                            progress=False)
    assert not out.exists()  # refused before anything was written
    rc = collect_mod.main(["--out", str(out), "--scenario", str(no_ft_scenario), "--total-s", "20",
                           "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "ft_sensor.enabled = false" in err and "F/T" in err
    # a trial alone (held-out collections run trials directly) is refused too
    from afrg_robot_sim.cell import load_scenario

    settings = collect_mod.CollectSettings(total_s=20.0)
    spec = collect_mod.plan_trials(settings, load_scenario(no_ft_scenario).geometry)[0]
    with pytest.raises(collect_mod.CollectError, match=r"ft_sensor.enabled = false"):
        collect_mod.run_trial(spec, None, load_scenario(no_ft_scenario), settings)


def test_a_cell_run_with_ft_feedback_is_refused_without_ft(no_ft_scenario, tmp_path):
    spec = CellRunSpec("noft", str(no_ft_scenario), 0, "ft", (), model_path="")
    with pytest.raises(ValueError, match=r"feedback 'ft'.*ft_sensor.enabled = false"):
        check_ft_feedback(spec)
    with pytest.raises(ValueError, match="ft_sensor.enabled = false"):
        run_in_process(spec)
    check_ft_feedback(CellRunSpec("noft", str(no_ft_scenario), 0, "acoustic", (), model_path=""))
    check_ft_feedback(CellRunSpec("ft", "", 0, "ft", (), model_path=""))


# ------------------------------------------------------------------ the summary without a wrench


def _status(t, state, reason=""):
    return JobStatus(seq=0, t=t, job_id="j", state=state, reason=reason)


def test_the_summary_without_a_wrench_scores_on_the_true_force_and_says_so():
    trace = RunTrace()
    rate, target = 100.0, 3.0
    rng = np.random.default_rng(1)
    for k in range(800):
        t = k / rate
        fn = 0.0 if t < 1.0 else min(target, 3.0 * (t - 1.0)) + 0.02 * rng.standard_normal()
        trace.truth_fn[k] = fn
        trace.estimate[k] = fn + 0.05
        trace.tool_speed[k] = 1000.0
        trace.t_of_tick[k] = t
    trace.statuses = [_status(0.5, "approach"), _status(1.0, "contact"), _status(2.0, "grind"),
                      _status(7.5, "retract"), _status(7.9, "done")]
    s = summarize(trace, "j", target, 0.4, 0.1)
    assert s["measured_ticks"] == 0
    for key in ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct", "estimate_rmse_n"):
        assert math.isnan(s[key]), key  # nothing measured: no figure on the F/T force
    assert s["estimate_pairs"] == 0
    assert s["true_steady_state_error_n"] < 0.02 and s["true_force_std_n"] < 0.05
    assert s["true_rise_time_s"] > 0.0 and math.isfinite(s["true_overshoot_pct"])
    assert abs(s["estimate_true_rmse_n"] - 0.05) < 1e-9
    text = up.format_summary({**s, "feedback": "acoustic", "job": "fixed-point", "job_state": "done",
                              "job_reason": "", "realtime_factor": 1.0, "mode": "lockstep", "missed_ticks": 0})
    assert "no F/T sensor" in text and "nan" not in text
    # with a wrench the F/T rows are back
    trace.measured = dict(trace.truth_fn)
    s = summarize(trace, "j", target, 0.4, 0.1)
    assert s["measured_ticks"] == 800 and math.isfinite(s["steady_state_error_n"])


# ------------------------------------------------------------------ afrg up --no-ft


@pytest.mark.timeout(600)
def test_afrg_up_no_ft_grinds_on_acoustic_feedback_with_no_wrench_and_scores_on_the_true_force(stack_model,
                                                                                               tmp_path, capsys):
    run = run_afrg_up(tmp_path, "--no-ft", "--job", "fixed-point", "--duration-s", "4", "--feedback", "acoustic",
                      "--target-force-n", "3", "--model", str(stack_model), "--timeout-s", "400")
    summary, log, out = run.summary, run.log, run.out
    assert summary["job_state"] == "done" and summary["feedback"] == "acoustic", summary
    assert summary["ft_sensor"] is False
    # no Wrench was published: nothing measured, so no figure on the F/T force
    assert summary["measured_ticks"] == 0 and summary["estimate_pairs"] == 0
    assert summary["steady_state_error_n"] is None or math.isnan(summary["steady_state_error_n"])
    assert summary["ticks"] > 300 and summary["missed_ticks"] == 0
    sse = summary["true_steady_state_error_n"]
    assert sse is not None and math.isfinite(sse) and sse < 0.5, summary
    assert math.isfinite(summary["true_force_std_n"]) and summary["max_true_force_n"] < 7.0
    assert math.isfinite(summary["estimate_true_rmse_n"])
    assert summary["mean_depth_mm"] > 0.0
    assert "no F/T sensor" in log and "steady-state error (true force)" in log
    sim_logs = list((out / "logs").glob("robot_sim*"))
    assert sim_logs and "no F/T sensor" in "".join(p.read_text(errors="replace") for p in sim_logs)
    assert (out / "report.png").stat().st_size > 10_000
    with capsys.disabled():
        print(f"\nafrg up --no-ft: true-force SSE {sse:.3f} N, std {summary['true_force_std_n']:.3f} N, max "
              f"{summary['max_true_force_n']:.2f} N, estimate RMSE (true) {summary['estimate_true_rmse_n']:.3f} N")
