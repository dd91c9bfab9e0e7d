"""`afrg experiment`: short versions of the three experiments, and stack == in-process.

Short means a couple of seconds of grinding per trial and fewer trials than the paper; the
full-length runs are `afrg experiment all --out docs/results` (docs/experiments.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from afrg_shared.config import load_config
from afrg_stack.experiments import ExperimentConfig, main, run_experiment

SHORT = {
    "force-estimation": ["force_estimation.targets_n=[2.0, 4.0]", "force_estimation.points_per_level=2",
                         "force_estimation.point_s=1.5", "force_estimation.line_s=2.0"],
    "force-control": ["force_control.targets_n=[3.0]", "force_control.line_s=2.0"],
    "wear": ["wear.trials=3", "wear.trial_s=1.5", "wear.repetitions=2"],
}
REQUIRED = {
    "force-estimation": ("rmse_n", "baseline_rmse_n", "n_pairs"),
    "wear": ("ft_depth_spread_mm", "afrg_depth_spread_mm", "spread_ratio", "afrg_true_force_drift_n"),
}
CONTROL_KEYS = ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct", "depth_linearity_r2",
                "depth_line_residual_mm")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _check_outputs(out: Path, metrics: dict) -> None:
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["experiment"] == metrics["experiment"]
    for name in on_disk["figures"]:
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert on_disk["command"] in report and f"Seed: {on_disk['seed']}" in report
    # the model as metrics.json shows it (relative inside the working directory: reports get committed)
    assert f"model: `{on_disk['model']}` (sha256 {on_disk['model_sha256'][:16]})" in report
    assert "| paper | ours |" in report


def test_force_estimation_reports_rmse_of_both_estimators_per_level(tmp_path, stack_model):
    cfg = load_config(ExperimentConfig, overrides=SHORT["force-estimation"], env={})
    m = run_experiment("force-estimation", tmp_path, cfg, seed=3, model=str(stack_model), in_process=True,
                       progress=False, command="afrg experiment force-estimation (short)")
    _check_outputs(tmp_path, m)
    for key in REQUIRED["force-estimation"]:
        assert _finite(m[key]), key
    assert m["n_pairs"] > 300  # ~2 x (2 s line + 2 x 1.5 s points) of contact at 100 Hz
    assert set(m["per_level"]) == {"2", "4"}
    for level in m["per_level"].values():
        assert _finite(level["rmse_n"]) and _finite(level["baseline_rmse_n"]) and level["jobs_done"]
    assert {"estimation.png", "estimation_baseline.png", "estimation_traces.png"} <= set(m["figures"])


def test_wear_compares_depth_spread_of_ft_and_acoustic_feedback(tmp_path, stack_model):
    cfg = load_config(ExperimentConfig, overrides=SHORT["wear"], env={})
    m = run_experiment("wear", tmp_path, cfg, seed=5, model=str(stack_model), in_process=True, progress=False,
                       command="afrg experiment wear (short)")
    _check_outputs(tmp_path, m)
    for key in REQUIRED["wear"]:
        assert _finite(m[key]), key
    for method in ("ft", "acoustic"):
        reps = m["methods"][method]
        assert len(reps) == 2 and [r["seed"] for r in reps] == [5, 6]
        for r in reps:
            assert len(r["depths_mm"]) == 3 and all(d > 0 for d in r["depths_mm"])
            assert len(r["trials"]) == 3
    assert m["ft_depth_spread_mm"] >= 0 and m["afrg_depth_spread_mm"] >= 0
    assert {"wear_depths.png", "wear_forces.png"} <= set(m["figures"])


def test_stack_and_in_process_give_the_same_force_control_metrics(tmp_path, stack_model):
    """The same seed on both backends gives the same numbers.

    Lock-step makes every service deterministic; the one thing the stack does not fix is the
    tick at which the job request reaches the controller (the cell idles until then), so the
    in-process run replays the stack's recorded start ticks. The PSD encoder, both estimators
    and the controller then see bit-identical inputs (the codec carries float64 forces, the
    float32 PSD and the audio samples unchanged), so the metrics agree to rounding.
    """
    overrides = [*SHORT["force-control"], 'force_control.feedbacks=["acoustic", "ft"]']
    cfg = load_config(ExperimentConfig, overrides=overrides, env={})
    stack = run_experiment("force-control", tmp_path / "stack", cfg, seed=2, model=str(stack_model),
                           in_process=False, progress=False, command="afrg experiment force-control (short)")
    _check_outputs(tmp_path / "stack", stack)
    ticks = {r["name"]: r["start_ticks"] for r in stack["runs"]}
    local = run_experiment("force-control", tmp_path / "local", cfg, seed=2, model=str(stack_model),
                           in_process=True, progress=False, command="afrg experiment force-control (short)",
                           start_ticks=ticks)
    assert [r["start_ticks"] for r in local["runs"]] == [r["start_ticks"] for r in stack["runs"]]
    for feedback in ("acoustic", "ft"):
        s, p = stack["per_target"]["3"][feedback], local["per_target"]["3"][feedback]
        assert s["job_state"] == p["job_state"] == "done"
        for key in (*CONTROL_KEYS, "depth_mean_mm", "true_steady_state_error_n"):
            assert _finite(s[key]), (feedback, key)
            assert s[key] == pytest.approx(p[key], rel=1e-9, abs=1e-12), (feedback, key)
    assert _finite(stack["per_target"]["3"]["acoustic"]["estimate_rmse_n"])


def test_cli_refuses_bad_settings_naming_the_field(tmp_path, stack_model, capsys):
    code = main(["wear", "--out", str(tmp_path), "--model", str(stack_model), "--set", "wear.trial_s=-1"])
    assert code == 2
    assert "wear.trial_s" in capsys.readouterr().err
    assert not (tmp_path / "metrics.json").exists()


def test_regulate_force_holds_the_true_force_as_the_disc_wears(tmp_path, stack_model):
    """Issue 17 item 5: with the disc-life tracker's μ (work alone: the deterministic SUS304
    cell's sound does not change with wear) the acoustic loop holds the true force instead of the
    tool's load. README: on these three 15 s trials the drift is +0.581 N (removal) against
    +0.065 N (force), ratio 0.112; held at <= 0.3 (the target), the removal drift above 0.4 N.
    docs/controller.md has the full five-trial protocol (ratio 0.089)."""
    cfg = load_config(ExperimentConfig, overrides=["wear.trials=3", "wear.trial_s=15.0", "wear.repetitions=1",
                                                   'wear.methods=["acoustic", "regulate_force"]'], env={})
    m = run_experiment("wear", tmp_path, cfg, seed=5, model=str(stack_model), in_process=True, progress=False,
                       command="afrg experiment wear (regulate)")
    assert m["afrg_all_trials_complete"] and m["regulate_force_all_trials_complete"]
    assert m["afrg_true_force_drift_n"] > 0.4  # regulate = removal: the true force rises as μ falls
    assert m["regulate_force_drift_ratio"] <= 0.3, (m["regulate_force_true_force_drift_n"], m["afrg_true_force_drift_n"])
    assert "regulate = force" in (tmp_path / "report.md").read_text()
