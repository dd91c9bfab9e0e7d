"""`afrg bench estimator` runs and reports its figures (the numbers themselves are not asserted)."""

from __future__ import annotations

import json

from afrg_estimator.bench import main


def test_bench_reports_latency_percentiles_as_json(capsys, random_model_file):
    assert main(["--model", str(random_model_file), "--frames", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "estimator"
    for key in ("psdregnet_ms", "baseline_ms"):
        assert out[key]["n"] == 30
        assert out[key]["p99"] >= out[key]["p50"] > 0
    assert "machine" in out
