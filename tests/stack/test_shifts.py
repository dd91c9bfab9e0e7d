"""`afrg evaluate --shift`: levels, outputs and refusals (the figures are test_free_speed_heldout's)."""

from __future__ import annotations

import json

import pytest

from afrg_audio.free_speed import FreeSpeedSettings
from afrg_estimator.cli import _run_evaluate
from afrg_estimator.modelfile import SHIPPED_MODEL
from afrg_robot_sim.cell import Scenario
from afrg_stack import shifts
from afrg_stack.heldout import HeldoutSettings


def test_a_level_changes_only_its_fields_and_switches_on_only_its_effects():
    base = Scenario(material="aa6061")
    tool = shifts.level_scenario(base, {"tool_unit": 1001, "effects": ("tool_variation",)})
    assert tool.tool_unit == 1001 and tool.effects.on("tool_variation")
    assert not any(tool.effects.on(n) for n in tool.effects.names() if n != "tool_variation")
    sag = shifts.level_scenario(base, {"supply_voltage_ratio": 0.95})
    assert sag.supply_voltage_ratio == 0.95 and sag.effects == base.effects and sag.material == base.material
    assert all(0 < f.get("tool_unit", 1000) for _, f in shifts.SUITES["tool"])  # unit 0 is the training tool


def test_a_suite_writes_its_table_json_and_plot_with_both_encodings(tmp_path, monkeypatch):
    monkeypatch.setitem(shifts.SUITES, "supply", [("mains -5 %", {"supply_voltage_ratio": 0.95})])
    tiny = HeldoutSettings(targets_n=(3.0,), points_per_level=1, point_s=3.0, line_s=0.0, workers=1)
    result = shifts.run_suites(SHIPPED_MODEL, tmp_path, ["supply"], settings=tiny, seed=7,
                               free_speed=FreeSpeedSettings(measure=True, correct=True), progress=False)
    assert [r["level"] for r in result["levels"]] == ["nominal", "mains -5 %"]
    on_disk = json.loads((tmp_path / "shifts.json").read_text())
    assert on_disk["levels"][1]["fields"] == {"supply_voltage_ratio": 0.95}
    assert (tmp_path / "shifts.png").stat().st_size > 0
    nominal, sag = result["levels"]
    assert nominal["plain"]["rmse_vs_nominal"] == 1.0
    assert sag["plain"]["rmse_n"] > sag["free_speed"]["rmse_n"]  # the sag is what the reference undoes
    assert "| mains -5 % |" in shifts.format_table(result)
    # the confidence columns (docs/estimator.md): nominal frames stay confident and valid
    assert nominal["plain"]["mean_confidence"] > 0.99 and nominal["plain"]["fraction_below_min_confidence"] < 0.01
    assert 0.0 <= sag["free_speed"]["fraction_below_min_confidence"] <= 1.0


@pytest.mark.parametrize("argv, message", [
    (["--shift", "weather"], "is not one of"),
    (["--shift", "supply", "--dataset", "somewhere"], "takes no --dataset"),
])
def test_the_cli_refuses_an_unknown_suite_or_a_dataset(tmp_path, capsys, argv, message):
    assert _run_evaluate(["--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err
