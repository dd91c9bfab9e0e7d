"""`afrg dataset collect`: the paper's protocol on the simulated cell, recorded trial by trial, resumable."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from afrg_estimator.dataset import iter_trials, read_trial
from afrg_shared.procs import afrg_argv
from afrg_stack.collect import (TRAINING_UNIT_LIMIT, UNIT_FIELDS, CollectError, CollectSettings, collect,
                                plan_trials)

SHORT = dict(total_s=4.0, trial_s=1.0, targets_n=(2.0, 4.0), workers=1)


def test_the_default_plan_is_the_papers_protocol_balanced_over_modes_and_levels():
    from afrg_shared.cell import CellGeometry

    settings = CollectSettings()
    specs = plan_trials(settings, CellGeometry())
    assert sum(s.contact_s for s in specs) == pytest.approx(1400.0)
    combos = {(s.mode, s.target_force_n) for s in specs}
    assert combos == {(m, t) for m in ("continuous", "intermittent") for t in (2.0, 3.0, 4.0, 5.0, 7.0)}
    # the first ten trials already cover every combination (a partial run is balanced)
    assert {(s.mode, s.target_force_n) for s in specs[:10]} == combos
    # trials differ in point, seed and acoustic conditions, within the configured ranges
    assert len({s.scenario_seed for s in specs}) == len(specs)
    assert len({s.point_m for s in specs}) == len(specs)
    for s in specs:
        assert settings.disc_sharpness[0] <= s.disc_sharpness <= settings.disc_sharpness[1]
        assert settings.ambient_noise_db[0] <= s.ambient_noise_db <= settings.ambient_noise_db[1]
        assert (s.ramp_s > 0) == (s.mode == "continuous")
    # the plan is a function of the seed only
    assert plan_trials(settings, CellGeometry()) == specs
    assert plan_trials(CollectSettings(seed=1), CellGeometry()) != specs


def test_a_short_collect_records_every_trial_with_modes_logs_and_metadata(tmp_path):
    out = tmp_path / "ds"
    summary = collect(out, CollectSettings(**SHORT), progress=False)
    assert summary["trials"] == 4 and summary["recorded_now"] == 4
    trials = {t.name: t for t in iter_trials(out)}
    assert sorted((t.mode, t.target_force_n) for t in trials.values()) == [
        ("continuous", 2.0), ("continuous", 4.0), ("intermittent", 2.0), ("intermittent", 4.0)]
    for t in trials.values():
        meta = t.metadata
        assert meta["scenario"]["material"] == "aa6061" and meta["scenario"]["ambient_noise_db"] > 0
        assert meta["controller"]["feedback"] == "ft" and meta["trial"]["name"] == t.name
        # audio and force log cover the same span of simulation time
        audio_end = t.audio_start_time_s + t.audio.size / t.audio_sample_rate_hz
        assert abs(audio_end - t.force_t_s[-1]) < 0.02
        assert abs(t.audio_start_time_s - t.force_t_s[0]) < 0.02
        assert t.robot["q_rad"].shape == (t.force_t_s.size, 6)
        assert np.all(np.diff(t.force_t_s) > 0)
        # the tool touched the work and came off it again
        assert t.truth["fn_true_n"].max() > 0.8 * t.target_force_n
        assert t.truth["fn_true_n"][0] == 0.0 and t.truth["fn_true_n"][-1] == 0.0

    def rise(t):  # true force 0.3 s after contact, as a share of the target
        fn, time_s = t.truth["fn_true_n"], t.truth["t_s"]
        touch = time_s[np.argmax(fn > 0.5)]
        return float(np.interp(touch + 0.3, time_s, fn)) / t.target_force_n

    by = {(t.mode, t.target_force_n): t for t in trials.values()}
    # intermittent: stepped, nearly there after 0.3 s; continuous: still low on its ramp
    assert rise(by[("intermittent", 4.0)]) > 0.6
    assert rise(by[("continuous", 4.0)]) < 0.45


def test_a_killed_collect_keeps_its_completed_trials_and_the_rerun_skips_them(tmp_path):
    out = tmp_path / "ds"
    argv = afrg_argv("dataset", "collect", "--out", str(out), "--no-progress",
                     "--set", "dataset.total_s=6", "--set", "dataset.trial_s=1.5",
                     "--set", "dataset.targets_n=[2.0, 4.0]", "--set", "dataset.workers=1")
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if list(out.glob("*.h5")) and list(out.glob("*.h5.partial")):
                break  # one trial complete, the next one half written
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        proc.stderr.close()
    complete = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.h5")}
    assert 1 <= len(complete) < 4
    for name in complete:
        read_trial(out / name)  # readable despite the kill
    assert list(out.glob("*.h5.partial"))

    settings = CollectSettings(total_s=6.0, trial_s=1.5, targets_n=(2.0, 4.0), workers=1)
    summary = collect(out, settings, progress=False)
    assert summary["skipped"] == len(complete)
    assert summary["recorded_now"] == 4 - len(complete)
    assert not list(out.glob("*.h5.partial"))
    # the completed trials were not rewritten
    for name, stamp in complete.items():
        p = out / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamp
    assert len(list(iter_trials(out))) == 4
    assert collect(out, settings, progress=False)["recorded_now"] == 0

    # resuming with other settings would mix two datasets: refused
    with pytest.raises(CollectError, match="other settings"):
        collect(out, CollectSettings(total_s=6.0, trial_s=1.5, targets_n=(2.0, 4.0), seed=9), progress=False)
    assert json.loads((out / "collect.json").read_text())["settings"]["seed"] == 0
    # ... and so would a directory left over from other simulator code
    manifest = json.loads((out / "collect.json").read_text())
    manifest["simulator"] = "0" * 16
    (out / "collect.json").write_text(json.dumps(manifest))
    with pytest.raises(CollectError, match="other settings"):
        collect(out, settings, progress=False)


def test_collect_is_reachable_from_the_estimators_dataset_command(tmp_path):
    out = subprocess.run(afrg_argv("dataset", "collect", "--help"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--out" in out.stdout and "resum" in out.stdout.lower()
    bad = subprocess.run(afrg_argv("dataset", "collect", "--out", str(tmp_path / "x"),
                                   "--set", "dataset.trial_s=0"), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "trial_s" in bad.stderr


REALISTIC = Path(__file__).resolve().parents[2] / "services" / "robot_sim" / "scenarios" / "aa6061_realistic.toml"


def test_the_randomized_plan_draws_each_trials_units_from_the_ranges_and_keeps_the_papers_trials():
    from afrg_shared.cell import CellGeometry

    paper = plan_trials(CollectSettings(), CellGeometry())
    settings = CollectSettings(protocol="randomized")
    randomized = plan_trials(settings, CellGeometry())
    assert all(not s.units() for s in paper)  # one setup: the base scenario's units
    # the same points, seeds and conditions: only the units are added
    strip = {name: None for name in UNIT_FIELDS}
    assert [dataclasses.replace(s, **strip) for s in randomized] == paper
    for s in randomized:
        assert settings.tool_units[0] <= s.tool_unit <= settings.tool_units[1]
        assert settings.disc_units[0] <= s.disc_unit <= settings.disc_units[1]
        assert settings.mic_mounts[0] <= s.mic_mount <= settings.mic_mounts[1]
        assert settings.supply_voltage_ratio[0] <= s.supply_voltage_ratio <= settings.supply_voltage_ratio[1]
        assert s.factory in settings.factories
    # every unit of the ranges is used (70 trials over 4 tools, 16 discs, 4 mounts)
    assert {s.tool_unit for s in randomized} == set(range(4))
    assert len({s.disc_unit for s in randomized}) >= 14
    assert {s.factory for s in randomized} == set(settings.factories)


def test_randomized_held_out_trials_never_use_a_training_unit():
    from afrg_robot_sim.cell import Scenario
    from afrg_stack.heldout import HeldoutSettings, plan_heldout

    train = CollectSettings(protocol="randomized")
    specs = plan_heldout(HeldoutSettings(units="randomized"), Scenario(), seed=5)
    for s in specs:
        assert min(s.tool_unit, s.disc_unit, s.mic_mount) >= TRAINING_UNIT_LIMIT > train.disc_units[1]
        assert train.supply_voltage_ratio[0] <= s.supply_voltage_ratio <= train.supply_voltage_ratio[1]
    assert len({s.tool_unit for s in specs}) == len(specs)  # a fresh tool for every trial
    assert all(not s.units() for s in plan_heldout(HeldoutSettings(), Scenario(), seed=5))


@pytest.mark.parametrize("field, value", [("tool_units", "[3, 1]"), ("supply_voltage_ratio", "[1.0]"),
                                          ("factories", "[]"), ("protocol", '"mixed"')])
def test_a_bad_protocol_setting_is_refused_naming_the_field(field, value):
    from afrg_shared.config import ConfigError, load_config
    from afrg_stack.collect import CollectConfig

    with pytest.raises(ConfigError, match=f"dataset.{field}"):
        load_config(CollectConfig, overrides=[f"dataset.{field}={value}"])


def test_a_randomized_collection_records_its_units_and_the_model_trained_on_it_records_the_collection(tmp_path):
    from afrg_estimator.cli import _run_train
    from afrg_estimator.evaluate import evaluate_dataset
    from afrg_estimator.modelfile import load_model
    from afrg_robot_sim import code_fingerprint

    out = tmp_path / "ds"
    settings = CollectSettings(protocol="randomized", **SHORT)
    collect(out, settings, scenario_path=REALISTIC, progress=False)
    manifest = json.loads((out / "collect.json").read_text())
    assert manifest["settings"]["protocol"] == "randomized" and manifest["simulator"] == code_fingerprint()
    assert set(manifest["units"]) == set(manifest["trials"])
    for t in iter_trials(out):
        units = manifest["units"][t.name]
        assert {k: t.metadata["scenario"][k] for k in units} == units  # the cell really had these units
        assert t.metadata["scenario"]["effects"]["enabled"] is True
    # the other protocol on the same directory is another dataset: refused
    with pytest.raises(CollectError, match="other settings"):
        collect(out, CollectSettings(**SHORT), scenario_path=REALISTIC, progress=False)

    model = tmp_path / "m.pt"
    assert _run_train(["--dataset", str(out), "--out", str(model), "--free-speed", "--no-progress", "--threads", "1",
                       "--set", "train.epochs=1", "--set", "train.stack_stride=20"]) == 0
    meta = load_model(model).metadata
    assert meta["dataset_manifest"] == manifest  # protocol, seed, units, simulator version
    assert meta["free_speed"]["correct"] is True
    # evaluated with the encoding it was trained on, without being told
    summary = evaluate_dataset(model, out, tmp_path / "eval", plots=False)
    assert summary["free_speed"]["correct"] is True and summary["free_speeds_hz"]
