"""`afrg bench estimator` runs and reports its figures (the numbers themselves are not asserted)."""

from __future__ import annotations

import json
import os

from afrg_estimator.bench import main


def test_bench_reports_latency_percentiles_as_json(capsys, random_model_file):
    assert main(["--model", str(random_model_file), "--frames", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "estimator"
    for key in ("psdregnet_ms", "baseline_ms"):
        assert out[key]["n"] == 30
        assert out[key]["p99"] >= out[key]["p50"] > 0
    assert "machine" in out


def test_bench_cells_reports_throughput_gemm_fraction_and_latency_per_cell_count(capsys, random_model_file):
    policy = os.sched_getscheduler(0)
    assert main(["--model", str(random_model_file), "--cells", "1,2", "--seconds", "1.5", "--json"]) == 0
    # the estimator it started ran at real-time priority, this process did not: the test's later
    # children (lock-step services) would inherit it and starve the machine
    assert os.sched_getscheduler(0) == policy
    out = json.loads(capsys.readouterr().out)
    assert [p["cells"] for p in out["per_cells"]] == [1, 2] and out["cells"] == 2
    assert out["flop_per_frame"] == 2 * (16 * 33 * 38 * 25 + 32 * 31 * 36 * 16 * 25 + 512 * 64 + 64)
    assert out["gemm_peak_gflop_s"] > 0
    for p in out["per_cells"]:
        assert p["frames_per_s"] > 0 and p["gemm_fraction"] == p["network_gflop_s"] / out["gemm_peak_gflop_s"]
        rt = p["realtime"]
        assert rt["frames"] == p["cells"] * 75 and 0 < rt["answered"] <= rt["frames"]
        assert rt["latency_p99_ms"] >= rt["latency_p50_ms"] > 0 and 0 <= rt["late_fraction"] <= 1
    assert (out["frames_per_s"], out["gemm_fraction"], out["latency_p99_ms"]) == \
        (out["per_cells"][-1]["frames_per_s"], out["per_cells"][-1]["gemm_fraction"],
         out["per_cells"][-1]["realtime"]["latency_p99_ms"])


def test_bench_cells_refuses_a_bad_cell_count(capsys):
    assert main(["--cells", "0,x"]) == 2
    assert "--cells" in capsys.readouterr().err
