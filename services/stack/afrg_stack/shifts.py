"""`afrg evaluate --shift SUITE`: held-out trials on cells that differ from the training cell.

A suite is a list of levels; each level is the base scenario with a few fields changed (the
mains voltage, another tool unit). For every level the held-out trials of `afrg evaluate` are
simulated (same plan, same held-out seeds) and both estimators of the model file run over them;
with ``free_speed`` a second column encodes the frames relative to the tool's free-running speed
(docs/audio.md). Output: a table, ``shifts.json`` and ``shifts.png`` (RMSE per level). Each row
also has PSDRegNet's mean confidence, the fraction of its pairs below ``min_confidence`` (what
the service would publish invalid) and the RMSE over the pairs still valid (``rmse_valid_n``;
docs/estimator.md, "Confidence"): does the confidence fall where the error grows?

With ``calibrate_s`` (``afrg evaluate --shift ... --calibrate-s 60``) every level also simulates
that much of the calibration job on its own cell (:mod:`afrg_stack.calibsim`, seeds of the
calibration domain), calibrates the model on it (``afrg calibrate``) and evaluates the calibrated
model on the same held-out trials: the ``calibrated`` column, beside the uncalibrated one.

Suites, each on held-out units and values no training collection uses (the randomized
collection draws tool/disc units 0-3/0-15, mounts 0-3, mains 0.97-1.03, profiles workshop and
factory, sharpness 0.85-1, AA6061):

* ``supply``: mains 3 % and 5 % low and high (no-load speed ~ V, stall torque ~ V^2);
* ``tool``: three tool units 1001-1003 drawn from the unit spread;
* ``drift``: the mains drifting and sagging and the winding heating up during the trials:
  what a reference taken before the pass cannot follow;
* ``disc``: three disc units 1001-1003 (mu, wear constant, run-out, radius, break-in);
* ``mount``: three microphone mounts 1001-1003 (structural modes, mic chain);
* ``factory``: the profiles no collection draws (quiet, heavy) and heavy at 95 dB;
* ``material``: SUS304 instead of AA6061;
* ``wear``: disc sharpness 0.7, 0.5, 0.3;
* ``clock``: the audio clock's offset up to 30 and 60 ms and skew of 100 and 200 ppm.

On the deterministic cell (the default base) a level switches on only the effects it needs
(``effects``), so nothing else differs; on a realistic base (``--scenario`` with
``[effects] enabled = true``) every effect stays on and only the level's fields change.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from .heldout import HeldoutSettings, simulate_heldout

#: suite -> [(level name, scenario fields)]
SUITES: dict[str, list[tuple[str, dict]]] = {
    "supply": [(f"mains {p:+d} %", {"supply_voltage_ratio": 1.0 + p / 100.0}) for p in (-5, -3, 3, 5)],
    "tool": [(f"tool unit {k}", {"tool_unit": k, "effects": ("tool_variation",)}) for k in (1001, 1002, 1003)],
    "drift": [("mains drift, sags, heating", {"effects": ("supply_drift", "supply_sags", "motor_heating")})],
    "disc": [(f"disc unit {k}", {"disc_unit": k, "effects": ("disc_variation", "radius_shrink", "break_in", "runout",
                                                            "rotation_sources")}) for k in (1001, 1002, 1003)],
    "mount": [(f"mic mount {k}", {"mic_mount": k, "effects": ("mount_modes", "mic_chain")})
              for k in (1001, 1002, 1003)],
    "factory": [(name, {"factory": profile, "ambient_noise_db": db,
                        "effects": ("factory_profile", "second_tool", "compressor")})
                for name, profile, db in (("profile quiet", "quiet", 85.0), ("profile heavy", "heavy", 85.0),
                                          ("profile heavy 95 dB", "heavy", 95.0))],
    "material": [("SUS304", {"material": "sus304"})],
    "wear": [(f"sharpness {s:g}", {"disc_sharpness": s}) for s in (0.7, 0.5, 0.3)],
    "clock": [(f"clock {ms} ms, {ppm} ppm", {"audio_clock": {"max_offset_s": ms / 1000.0, "skew_sigma_ppm": ppm,
                                                             "skew_limit_ppm": ppm},
                                            "effects": ("clock_offset",)})
              for ms, ppm in ((30, 100), (60, 200))],
}


def level_scenario(base, fields: dict):
    """The base scenario with a level's fields. On the deterministic cell ``effects`` names the
    only effects switched on; on a realistic base (effects enabled) every effect stays as it is.
    A mapping value replaces fields of that scenario section (``audio_clock``)."""
    from afrg_robot_sim.effects import EffectsSettings

    fields = dict(fields)
    only = fields.pop("effects", None)
    if only is not None and not base.effects.enabled:
        off = {name: False for name in EffectsSettings().names()}
        fields["effects"] = EffectsSettings(enabled=True, **{**off, **{name: True for name in only}})
    for name, value in list(fields.items()):
        if isinstance(value, dict):
            fields[name] = dataclasses.replace(getattr(base, name), **value)
    return dataclasses.replace(base, **fields)


def run_suites(model_path: str | os.PathLike, out: str | os.PathLike, suites: Sequence[str], *,
               settings: HeldoutSettings = HeldoutSettings(), seed: int = 0, free_speed=None,
               scenario_path: str | os.PathLike | None = None, progress: bool = True,
               calibrate_s: float = 0.0, calibrate_settings=None) -> dict:
    """Evaluate the model on every level of ``suites`` (plus the nominal cell, the base scenario:
    ``scenario_path`` or the default cell); returns shifts.json. The ``plain`` column is the
    encoding the model was trained on (``afrg train --free-speed`` models: relative to the free
    speed)."""
    from afrg_estimator.evaluate import evaluate_dataset

    from .collect import load_base_scenario

    out = Path(out)
    base = load_base_scenario(scenario_path)
    levels = [("nominal", "nominal", {})] + [(s, name, f) for s in suites for name, f in SUITES[s]]
    rows = []
    for suite, name, fields in levels:
        slug = name.replace(" ", "_").replace("%", "pct").replace("+", "p").replace("-", "m")
        data = simulate_heldout(out / f"heldout_{slug}", settings, base_scenario=level_scenario(base, fields),
                                seed=seed, progress=progress)
        row = {"suite": suite, "level": name, "fields": fields}
        variants = [("plain", None)] + ([("free_speed", free_speed)] if free_speed is not None else [])
        for label, fs in variants:
            m = evaluate_dataset(model_path, data, out / f"eval_{slug}_{label}", plots=False, free_speed=fs)
            row[label] = {"rmse_n": m["rmse_n"], "bias_n": m["bias_n"], "mae_n": m["mae_n"],
                          "baseline_rmse_n": m.get("baseline", {}).get("rmse_n", math.nan),
                          "free_speeds_hz": m.get("free_speeds_hz"),
                          "mean_confidence": m.get("mean_confidence", math.nan),
                          "fraction_below_min_confidence": m.get("fraction_below_min_confidence", math.nan),
                          "rmse_valid_n": m.get("confidence", {}).get("rmse_at_or_above_n", math.nan)}
        if calibrate_s > 0:
            from .calibsim import calibrated_metrics

            m = calibrated_metrics(model_path, data, out / f"calibrated_{slug}", level_scenario(base, fields),
                                   seed=seed, calibrate_s=calibrate_s, settings=calibrate_settings, progress=progress)
            row["calibrated"] = {"rmse_n": m["rmse_n"], "bias_n": m["bias_n"], "mae_n": m["mae_n"],
                                 "per_target": m["per_target"], "n_pairs": m["n_pairs"],
                                 "mean_confidence": m.get("mean_confidence", math.nan),
                                 "fraction_below_min_confidence": m.get("fraction_below_min_confidence", math.nan),
                                 "calibration": m["calibration"], "calibration_wall_s": m["calibration_wall_s"]}
        rows.append(row)
    nominal = rows[0]
    for row in rows:
        for label in ("plain", "free_speed"):
            if label in row:
                row[label]["rmse_vs_nominal"] = row[label]["rmse_n"] / nominal[label]["rmse_n"]
        if "calibrated" in row:  # against the uncalibrated model on its own cell, the in-distribution figure
            row["calibrated"]["rmse_vs_nominal"] = row["calibrated"]["rmse_n"] / nominal["plain"]["rmse_n"]
            row["calibrated"]["improvement"] = row["plain"]["rmse_n"] / row["calibrated"]["rmse_n"]
    result = {"model": str(model_path), "heldout_seed": seed, "calibrate_s": calibrate_s, "scenario": str(scenario_path or "default"), "settings": dataclasses.asdict(settings),
              "free_speed": None if free_speed is None else dataclasses.asdict(free_speed), "levels": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "shifts.json").write_text(json.dumps(result, indent=2, default=float))
    _plot(out / "shifts.png", rows)
    return result


def format_table(result: dict) -> str:
    labels = [lb for lb in ("plain", "free_speed") if lb in result["levels"][0]]
    if "calibrated" in result["levels"][0]:
        return format_calibrated_table(result)
    head = "| level | " + " | ".join(f"{lb} RMSE N (x nominal) | {lb} bias N | {lb} baseline RMSE N | "
                                     f"{lb} mean confidence | {lb} below min | {lb} RMSE N of valid" for lb in labels)
    lines = [head + " |", "|" + "---|" * (1 + 6 * len(labels))]
    for row in result["levels"]:
        cells = []
        for lb in labels:
            r = row[lb]
            cells += [f"{r['rmse_n']:.3f} ({r['rmse_vs_nominal']:.2f})", f"{r['bias_n']:+.3f}", f"{r['baseline_rmse_n']:.3f}",
                      f"{r.get('mean_confidence', math.nan):.3f}",
                      f"{r.get('fraction_below_min_confidence', math.nan):.2%}", f"{r.get('rmse_valid_n', math.nan):.3f}"]
        lines.append(f"| {row['level']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_calibrated_table(result: dict) -> str:
    """Per level: RMSE before and after calibration (x the uncalibrated nominal), bias, the factor."""
    lines = ["| level | RMSE N before (x nominal) | bias before N | RMSE N calibrated (x nominal) | bias calibrated N "
             "| before / calibrated | 2 / 3 / 4 N calibrated |", "|---|---|---|---|---|---|---|"]
    for row in result["levels"]:
        p, c = row["plain"], row["calibrated"]
        levels = " / ".join(f"{c['per_target'][k]['rmse_n']:.3f}" for k in sorted(c["per_target"], key=float))
        lines.append(f"| {row['level']} | {p['rmse_n']:.3f} ({p['rmse_vs_nominal']:.2f}) | {p['bias_n']:+.3f} | "
                     f"{c['rmse_n']:.3f} ({c['rmse_vs_nominal']:.2f}) | {c['bias_n']:+.3f} | {c['improvement']:.2f} | "
                     f"{levels} |")
    return "\n".join(lines)


def _plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    x = range(len(rows))
    for label, style in (("plain", "o-"), ("free_speed", "s-"), ("calibrated", "^-")):
        if label in rows[0]:
            ax.plot(x, [r[label]["rmse_n"] for r in rows], style, label=f"PSDRegNet ({label.replace('_', ' ')})")
    ax.set_xticks(list(x), [r["level"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("held-out RMSE (N)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(suite: str, *, model_path: str, out: str, seed: int | None, argv: Sequence[str] = (),
         free_speed=None, scenario: str | None = None, calibrate_s: float = 0.0) -> int:
    """Called by `afrg evaluate --shift SUITE` (``all``: every suite)."""
    from afrg_estimator.dataset import DatasetError
    from afrg_estimator.modelfile import ModelFileError
    from afrg_shared.config import ConfigError

    from .collect import CollectError
    from .heldout import heldout_and_calibrate_settings

    suites = list(SUITES) if suite == "all" else [suite]
    if any(s not in SUITES for s in suites):
        print(f"afrg evaluate: --shift {suite!r} is not one of {[*SUITES, 'all']}", file=sys.stderr)
        return 2
    try:
        settings, calibrate_settings = heldout_and_calibrate_settings(argv)
        result = run_suites(model_path, out, suites, settings=settings, seed=0 if seed is None else seed,
                            free_speed=free_speed, scenario_path=scenario, calibrate_s=calibrate_s,
                            calibrate_settings=calibrate_settings)
    except (ConfigError, CollectError, DatasetError, ModelFileError, OSError, ValueError) as exc:
        print(f"afrg evaluate: {exc}", file=sys.stderr)  # CalibrationRefused is a ValueError
        return 2
    print(format_table(result))
    print(f"wrote {out}/shifts.json and {out}/shifts.png")
    return 0


__all__ = ["SUITES", "level_scenario", "run_suites", "format_table", "main"]
