"""`afrg bench stack --cells 2 --pipelined` runs and reports its figures (not asserted: a benchmark)."""

from __future__ import annotations

import json

import pytest

from afrg_stack.bench_stack import main


@pytest.mark.timeout(600)
def test_bench_stack_reports_each_cells_factor_serial_and_pipelined(capsys):
    assert main(["--cells", "2", "--lockstep-s", "1", "--realtime-s", "0", "--pipelined", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for mode in ("lockstep", "pipelined"):
        fig = out[mode]
        assert fig["cells"] == 2 and len(fig["per_cell_realtime_factor"]) == 2
        assert all(f > 0 for f in fig["per_cell_realtime_factor"])  # both cells ticked
        assert fig["cells_per_realtime"] == pytest.approx(sum(fig["per_cell_realtime_factor"]))
    assert out["lockstep"]["latency_us"]["n"] > 0  # serial: each command waits for its tick's PSD frame
    assert out["pipelined"]["speedup"] == out["pipelined"]["realtime_factor"] / out["lockstep"]["realtime_factor"]
