"""`afrg dataset collect`: the paper's training dataset, recorded on the simulated cell.

The protocol of the paper ("Dataset"): F/T-controlled fixed-point grinding in a factory, two
modes — **continuous** (the force target ramps from contact up to the target, so the force
sweeps every value below it) and **intermittent** (the target is stepped straight to its value)
— at five target levels (2, 3, 4, 5, 7 N), 1400 s in total.

Here every trial is one ``fixed-point`` job of the real controller core
(:class:`afrg_controller.controller.Controller`, F/T feedback, in process, lock-step) on a fresh
:class:`afrg_robot_sim.cell.SimulatedCell` (AA6061, factory noise). Each trial has its own
point on the edge, scenario seed, disc sharpness, ambient level and microphone gain, drawn from
one collection seed, so the model sees more than one acoustic condition. Trials are written
by the estimator's :class:`afrg_estimator.dataset.DatasetRecorder` — the recorder a real cell
uses — from the start of the approach to the end of the retract: raw audio, wrench, robot
state, simulator truth, all on the simulation clock, with the scenario, the controller settings
and the collection settings as metadata.

A killed run keeps every completed trial (one HDF5 file per trial, renamed into place when
complete); running the same command again skips them. ``collect.json`` in the dataset
directory records the settings; resuming with other settings is refused.

Trials are independent (own cell, own seed), so they run in ``workers`` processes and the
result does not depend on how many.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from afrg_robot_sim.scenario import FACTORY_PROFILES
from afrg_shared.config import ConfigError, check_settings, load_config, section, setting, to_dict

COLLECT_MANIFEST = "collect.json"
PROTOCOLS = ("paper", "randomized")
#: Unit indices below this are the training units' domain; held-out trials draw theirs at or above it.
TRAINING_UNIT_LIMIT = 1_000_000

#: SeedSequence spawn-key domains: training trials and held-out trials never share a seed.
SEED_DOMAIN_TRAIN = 0
SEED_DOMAIN_HELDOUT = 1
SEED_DOMAIN_CALIBRATION = 2


@dataclass(frozen=True)
class CollectSettings:
    """The ``[dataset]`` section of ``afrg dataset collect``."""

    total_s: float = setting(1400.0, lo=1.0, hi=1e5, help="total time in contact over all trials (paper: 1400 s)")
    targets_n: tuple[float, ...] = setting((2.0, 3.0, 4.0, 5.0, 7.0), lo=0.6, hi=8.0,
                                           help="target force levels (paper: 2, 3, 4, 5, 7 N)")
    modes: tuple[str, ...] = setting(("continuous", "intermittent"), choices=("continuous", "intermittent"))
    trial_s: float = setting(20.0, lo=1.0, hi=600.0,
                             help="nominal time in contact per trial (total_s is split into trials this long)")
    ramp_fraction: float = setting(0.6, lo=0.05, hi=1.0,
                                   help="continuous mode: the ramp to the target takes this share of the trial")
    seed: int = setting(0, lo=0, hi=2**31 - 1, help="drives every trial's point, scenario seed and conditions")
    point_margin_m: float = setting(0.004, lo=0.001, hi=0.05, help="points stay this far from the edge ends")
    disc_sharpness: tuple[float, ...] = setting((0.85, 1.0), lo=0.0, hi=1.0, help="range (lo, hi) per trial")
    ambient_noise_db: tuple[float, ...] = setting((78.0, 90.0), lo=0.0, hi=130.0, help="range (lo, hi) per trial")
    mic_gain_db: tuple[float, ...] = setting((-6.0, 6.0), lo=-60.0, hi=60.0, help="range (lo, hi) per trial")
    control_rate_hz: float = setting(100.0, lo=10.0, hi=1000.0)
    workers: int = setting(2, lo=1, hi=64, help="processes (trials are independent)")
    audio_dtype: str = setting("float32", choices=("float32", "int16"))
    # controller settings of the collection (a 7 N target needs a hard limit above 7 N)
    force_limit_n: float = setting(9.0, lo=1.0, hi=12.0, help="controller hard limit while collecting")
    transit_speed_m_s: float = setting(0.1, lo=0.001, hi=0.2, help="faster transit: less time not recorded")
    safe_height_m: float = setting(0.005, lo=0.003, hi=0.05, help="transit height above the top")
    # the protocol: "paper" = one setup, the base scenario's units (the paper's 1400 s); "randomized" =
    # every trial draws its units from the ranges below (REALISM.md, scenario contract)
    protocol: str = setting("paper", choices=PROTOCOLS, help="paper: one setup; randomized: units drawn per trial")
    tool_units: tuple[int, ...] = setting((0, 3), lo=0, hi=TRAINING_UNIT_LIMIT - 1,
                                          help="randomized: tool unit indices, range [lo, hi] inclusive")
    disc_units: tuple[int, ...] = setting((0, 15), lo=0, hi=TRAINING_UNIT_LIMIT - 1,
                                          help="randomized: disc unit indices, range [lo, hi] inclusive")
    mic_mounts: tuple[int, ...] = setting((0, 3), lo=0, hi=TRAINING_UNIT_LIMIT - 1,
                                          help="randomized: mic mount indices, range [lo, hi] inclusive")
    supply_voltage_ratio: tuple[float, ...] = setting((0.97, 1.03), lo=0.80, hi=1.15,
                                                      help="randomized: mains / nominal, range (lo, hi)")
    factories: tuple[str, ...] = setting(("workshop", "factory"), choices=FACTORY_PROFILES,
                                         help="randomized: ambient profiles drawn from")

    def __post_init__(self) -> None:
        for name in ("tool_units", "disc_units", "mic_mounts", "supply_voltage_ratio"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1]:
                raise ConfigError(f"dataset.{name} = {list(lo_hi)} must be a range [lo, hi] with lo <= hi")
        if not self.factories:
            raise ConfigError("dataset.factories must not be empty")
        for name in ("disc_sharpness", "ambient_noise_db", "mic_gain_db"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1]:
                raise ConfigError(f"dataset.{name} = {list(lo_hi)} must be a range [lo, hi] with lo <= hi")
        if not self.targets_n or not self.modes:
            raise ConfigError("dataset.targets_n and dataset.modes must not be empty")
        if max(self.targets_n) >= self.force_limit_n - 0.3:
            raise ConfigError(f"dataset.force_limit_n = {self.force_limit_n} must exceed the largest target "
                              f"{max(self.targets_n)} N by more than the controller's 0.3 N trip margin")


@dataclass(frozen=True)
class CollectConfig:
    dataset: CollectSettings = section(CollectSettings)


@dataclass(frozen=True)
class TrialSpec:
    """One trial to record: a controller job on a cell with its own scenario."""

    name: str
    job: str  # "fixed-point" | "line"
    mode: str  # "continuous" | "intermittent"
    target_force_n: float
    contact_s: float  # fixed point: time in contact; line: its duration at the feed rate
    point_m: float  # fixed point / line start, metres from the edge start
    scenario_seed: int
    disc_sharpness: float
    ambient_noise_db: float
    mic_gain_db: float
    ramp_s: float = 0.0  # continuous: ramp duration from contact to the target
    length_m: float = 0.0  # line
    feed_rate_m_s: float = 0.0  # line
    # the units of the trial's cell; None = the base scenario's (the paper protocol: one setup)
    tool_unit: int | None = None
    disc_unit: int | None = None
    mic_mount: int | None = None
    supply_voltage_ratio: float | None = None
    factory: str | None = None

    def units(self) -> dict:
        """The scenario fields this trial sets beyond the base scenario's."""
        return {name: getattr(self, name) for name in UNIT_FIELDS if getattr(self, name) is not None}


#: The scenario fields a randomized trial draws (TrialSpec.units).
UNIT_FIELDS = ("tool_unit", "disc_unit", "mic_mount", "supply_voltage_ratio", "factory")


@dataclass
class TrialOutcome:
    name: str
    recorded_s: float
    sim_s: float
    wall_s: float
    skipped: bool = False
    controller_metrics: dict = field(default_factory=dict)


class CollectError(RuntimeError):
    """A trial that could not be recorded (the controller refused or failed the job)."""


# --------------------------------------------------------------------------------------------
# planning


def edge_range_m(geometry, margin_m: float) -> tuple[float, float]:
    """Points of the edge (metres from its start) a job may grind at, ``margin_m`` from the ends."""
    half = 0.5 * geometry.disc_thickness_m
    return half + margin_m, geometry.workpiece_length_m - half - margin_m


def plan_trials(settings: CollectSettings, geometry) -> list[TrialSpec]:
    """The trials of a collection, interleaved over (mode, target) so a partial run is balanced."""
    combos = [(mode, float(target)) for target in settings.targets_n for mode in settings.modes]
    per_combo = max(1, int(round(settings.total_s / (len(combos) * settings.trial_s))))
    contact_s = settings.total_s / (len(combos) * per_combo)
    lo, hi = edge_range_m(geometry, settings.point_margin_m)
    specs = []
    for k in range(per_combo * len(combos)):
        mode, target = combos[k % len(combos)]
        rng = np.random.default_rng(np.random.SeedSequence(settings.seed, spawn_key=(SEED_DOMAIN_TRAIN, k)))
        draw = lambda lo_hi: float(rng.uniform(lo_hi[0], lo_hi[1]))  # noqa: E731
        specs.append(TrialSpec(
            name=f"trial_{k:04d}_{mode}_{target:g}N", job="fixed-point", mode=mode, target_force_n=target,
            contact_s=round(contact_s, 6), point_m=round(float(rng.uniform(lo, hi)), 6),
            scenario_seed=int(rng.integers(0, 2**31 - 1)), disc_sharpness=draw(settings.disc_sharpness),
            ambient_noise_db=draw(settings.ambient_noise_db), mic_gain_db=draw(settings.mic_gain_db),
            ramp_s=round(settings.ramp_fraction * contact_s, 6) if mode == "continuous" else 0.0,
            # drawn after the paper protocol's draws, so its trials do not change with the protocol
            **(draw_units(rng, settings) if settings.protocol == "randomized" else {})))
    return specs


def draw_units(rng: np.random.Generator, settings: CollectSettings, *, unit_offset: int = 0) -> dict:
    """One randomized trial's units from the collection's ranges; ``unit_offset`` moves the unit
    indices into another domain (held-out trials: ``TRAINING_UNIT_LIMIT``, never a training unit)."""
    def unit(lo_hi) -> int:
        if unit_offset:  # a fresh unit from the same spread (units are drawn per index)
            return int(unit_offset + rng.integers(0, TRAINING_UNIT_LIMIT))
        return int(rng.integers(lo_hi[0], lo_hi[1] + 1))

    return {"tool_unit": unit(settings.tool_units), "disc_unit": unit(settings.disc_units),
            "mic_mount": unit(settings.mic_mounts),
            "supply_voltage_ratio": round(float(rng.uniform(*settings.supply_voltage_ratio)), 6),
            "factory": str(settings.factories[int(rng.integers(0, len(settings.factories)))])}


# --------------------------------------------------------------------------------------------
# one trial


def require_ft_sensor(scenario, where: str = "the scenario") -> None:
    """Refuse a scenario without F/T sensor: the dataset's labels are the F/T force and the
    trials are F/T-controlled. Raises :class:`CollectError` naming the field."""
    if not scenario.ft_sensor.enabled:
        raise CollectError(f"{where} has ft_sensor.enabled = false (robot_sim.scenario.ft_sensor.enabled): "
                           "the collection needs the F/T sensor, its labels are the F/T force and its trials "
                           "F/T-controlled; collect on a scenario with ft_sensor.enabled = true")


def trial_scenario(base, spec: TrialSpec):
    """The base scenario with the trial's seed, acoustic/disc conditions and units."""
    return dataclasses.replace(base, seed=spec.scenario_seed, disc_sharpness=spec.disc_sharpness,
                               ambient_noise_db=spec.ambient_noise_db, mic_gain_db=spec.mic_gain_db,
                               **spec.units())


def controller_settings(settings: CollectSettings, base=None):
    from afrg_controller.config import ControllerSettings

    base = base or ControllerSettings()
    out = dataclasses.replace(base, feedback="ft", force_limit_n=settings.force_limit_n,
                              transit_speed_m_s=settings.transit_speed_m_s, safe_height_m=settings.safe_height_m)
    check_settings(out)
    return out


def _tick_fields(obs) -> dict:
    """The values of one observation the recorder and the controller need (no messages built)."""
    return obs.values()


def _record_tick(writer, obs, r: dict, bias: tuple) -> None:
    t, tick = obs.t, obs.tick
    if len(r["samples"]):
        writer.append_audio(r["samples"], start_time_s=r["audio_t"], start_sample=r["start_sample"])
    writer.append_wrench(t, tick, r["normal_force"] - bias[0], r["force"] - bias[1], r["torque"] - bias[2])
    writer.append_robot_state(t, tick, r["q"], r["dq"], r["tcp"], r["quat"])
    tr = r["truth"]
    writer.append_truth(t, tick, fn_true_n=tr["fn_true_n"], ft_true_n=tr["ft_true_n"],
                        tool_speed_rad_s=tr["tool_speed_rad_s"], mu=tr["mu"], sharpness=tr["sharpness"],
                        in_contact=float(tr["in_contact"]))


def run_trial(spec: TrialSpec, recorder, base_scenario, settings: CollectSettings, *,
              controller_base=None, metadata: dict | None = None) -> TrialOutcome:
    """Simulate and record one trial; the file appears only if the job completed.

    Raises :class:`CollectError` if the controller refuses or fails the job (nothing is kept).
    """
    from afrg_controller.controller import APPROACH, CONTACT, GRIND, RETRACT, Controller
    from afrg_robot_sim.cell import SimulatedCell
    from afrg_shared.messages import JobRequest

    wall0 = time.perf_counter()
    scenario = trial_scenario(base_scenario, spec)
    require_ft_sensor(scenario, f"{spec.name}: the scenario")
    rate = settings.control_rate_hz
    cell = SimulatedCell(scenario, control_rate_hz=rate)
    csettings = controller_settings(settings, controller_base)
    ctl = Controller(csettings, rate)

    def deliver(o, r) -> None:
        ctl.update_robot_state(o.t, r["q"], r["dq"])
        ctl.update_feedback(o.t, r["normal_force"])
        ctl.update_measured_force(o.t, r["normal_force"])

    obs = cell.reset()
    r = _tick_fields(obs)
    deliver(obs, r)
    if spec.job == "line":
        request = JobRequest(seq=0, t=obs.t, action="start", job_id=spec.name, job="line",
                             target_force_n=spec.target_force_n, ramp_s=spec.ramp_s,
                             points_m=np.array([spec.point_m]), length_m=spec.length_m,
                             feed_rate_m_s=spec.feed_rate_m_s)
    else:
        request = JobRequest(seq=0, t=obs.t, action="start", job_id=spec.name, job="fixed-point",
                             target_force_n=spec.target_force_n, ramp_s=spec.ramp_s,
                             points_m=np.array([spec.point_m]), duration_s=spec.contact_s)
    status = ctl.start_job(request, obs.t)
    # the labels are biased like the controller's F/T force: on the reading at job start, out of
    # contact (the home pose), so the sensor's offset drift and tool-weight error stay out of them
    bias = (r["normal_force"], r["force"], r["torque"])
    if status.state == "refused":
        raise CollectError(f"{spec.name}: the controller refused the job: {status.reason}")
    meta = {**(metadata or {}), "source": "afrg dataset collect (simulated cell, F/T-controlled)",
            "trial": dataclasses.asdict(spec), "scenario": to_dict(scenario), "controller": to_dict(csettings),
            "collect": to_dict(settings), "feedback": "ft",
            "ft_bias": {"normal_force_n": float(bias[0]), "force_n": bias[1].tolist(), "torque_nm": bias[2].tolist()}}
    writer = recorder.begin_trial(spec.name, mode=spec.mode, target_force_n=spec.target_force_n,
                                  audio_sample_rate_hz=cell.sample_rate_hz, audio_dtype=settings.audio_dtype,
                                  metadata=meta)
    recorded_phases = (APPROACH, CONTACT, GRIND, RETRACT)
    recording = False
    first_t = math.nan
    max_ticks = int((spec.contact_s + 60.0) * rate)
    final = None
    try:
        for _ in range(max_ticks):
            out = ctl.step(obs.t)
            if not recording and ctl.phase in recorded_phases:
                recording, first_t = True, obs.t
            if recording:
                _record_tick(writer, obs, r, bias)
            for event in ctl.drain_events():
                if event.state in ("done", "failed", "stopped", "refused"):
                    final = event
            if not ctl.busy:
                break
            obs = cell.step(out.dq_rad_s)
            r = _tick_fields(obs)
            deliver(obs, r)
        if final is None or final.state != "done":
            why = "did not finish in time" if final is None else f"{final.state}: {final.reason}"
            raise CollectError(f"{spec.name}: the job {why}")
        writer.finish()
    except BaseException:
        writer.abort()
        raise
    return TrialOutcome(spec.name, recorded_s=obs.t - first_t, sim_s=obs.t, wall_s=time.perf_counter() - wall0,
                        controller_metrics=dict(final.metrics))


# --------------------------------------------------------------------------------------------
# many trials, in worker processes


_WORKER: dict[str, Any] = {}


def _worker_init(recorder, base_scenario, settings, metadata) -> None:
    _WORKER.update(recorder=recorder, base=base_scenario, settings=settings, metadata=metadata)


def _worker_run(spec: TrialSpec) -> TrialOutcome:
    w = _WORKER
    return run_trial(spec, w["recorder"], w["base"], w["settings"], metadata=w["metadata"])


def run_trials(specs: Sequence[TrialSpec], recorder, base_scenario, settings: CollectSettings, *,
               progress: bool = True, metadata: dict | None = None, desc: str = "collect") -> list[TrialOutcome]:
    """Record every spec not yet complete in ``recorder``'s directory (resume), in parallel."""
    from tqdm import tqdm

    done = [s for s in specs if recorder.is_complete(s.name)]
    todo = [s for s in specs if not recorder.is_complete(s.name)]
    outcomes = [TrialOutcome(s.name, 0.0, 0.0, 0.0, skipped=True) for s in done]
    total = sum(s.contact_s for s in specs)
    bar = tqdm(total=round(total, 1), unit="s", desc=desc, disable=not progress, file=sys.stderr,
               initial=round(sum(s.contact_s for s in done), 1), bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s "
               "[{elapsed}<{remaining}]")
    by_name = {s.name: s for s in todo}
    try:
        if settings.workers <= 1 or len(todo) <= 1:
            results: Iterable[TrialOutcome] = (run_trial(s, recorder, base_scenario, settings, metadata=metadata)
                                               for s in todo)
            for outcome in results:
                outcomes.append(outcome)
                bar.update(round(by_name[outcome.name].contact_s, 1))
        else:
            ctx = multiprocessing.get_context("fork")
            with ctx.Pool(min(settings.workers, len(todo)), initializer=_worker_init,
                          initargs=(recorder, base_scenario, settings, metadata)) as pool:
                # longest first: the pool does not end on one long straggler
                order = sorted(todo, key=lambda s: -s.contact_s)
                for outcome in pool.imap_unordered(_worker_run, order):
                    outcomes.append(outcome)
                    bar.update(round(by_name[outcome.name].contact_s, 1))
    finally:
        bar.close()
    return outcomes


def _manifest(settings: CollectSettings, base_scenario, specs: Sequence[TrialSpec]) -> dict:
    s = to_dict(settings)
    s.pop("workers", None)  # how many processes does not change the data
    from afrg_robot_sim import code_fingerprint
    # the simulator's code: a directory collected by older physics is refused, not reused
    return {"format": "afrg-collect", "simulator": code_fingerprint(), "settings": s,
            "base_scenario": to_dict(base_scenario), "trials": [sp.name for sp in specs],
            "units": {sp.name: sp.units() for sp in specs if sp.units()}}


def check_or_write_manifest(path: Path, manifest: dict) -> None:
    """Write ``collect.json``, or refuse to resume a directory collected with other settings."""
    file = path / COLLECT_MANIFEST
    if file.exists():
        try:
            old = json.loads(file.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        new = json.loads(json.dumps(manifest))
        if old != new:
            differ = sorted(k for k in set(new) | set(old or {}) if (old or {}).get(k) != new.get(k))
            raise CollectError(f"{path} was collected with other settings ({file}: {', '.join(differ)} differ; "
                               "'simulator' is the simulator's code); collect into a new directory or pass the "
                               "same settings to resume")
        return
    tmp = file.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, file)


def load_base_scenario(path: str | os.PathLike | None):
    from afrg_robot_sim.cell import Scenario, load_scenario

    if path is None:
        return Scenario(material="aa6061")  # defaults: new disc, 85 dB factory ambient
    return load_scenario(path)


def collect(out: str | os.PathLike, settings: CollectSettings = CollectSettings(), *,
            scenario_path: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Collect (or resume) the dataset in ``out``; returns a summary."""
    from afrg_estimator.dataset import DatasetRecorder

    base = load_base_scenario(scenario_path)
    require_ft_sensor(base, f"the scenario {scenario_path}" if scenario_path else "the scenario")
    specs = plan_trials(settings, base.geometry)
    out = Path(out)
    recorder = DatasetRecorder(out)  # also deletes the partial trial of a killed run
    check_or_write_manifest(out, _manifest(settings, base, specs))
    wall0 = time.perf_counter()
    outcomes = run_trials(specs, recorder, base, settings, progress=progress,
                          metadata={"scenario_file": str(scenario_path) if scenario_path else None})
    wall = time.perf_counter() - wall0
    new = [o for o in outcomes if not o.skipped]
    return {"path": str(out), "trials": len(specs), "recorded_now": len(new),
            "skipped": len(outcomes) - len(new), "contact_s": sum(s.contact_s for s in specs),
            "recorded_s_now": sum(o.recorded_s for o in new), "sim_s_now": sum(o.sim_s for o in new),
            "wall_s": wall, "workers": settings.workers}


# --------------------------------------------------------------------------------------------
# command line (called by `afrg dataset collect`)


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="afrg dataset collect",
                                description="Record the paper's dataset on the simulated cell (F/T-controlled "
                                            "fixed-point grinding, continuous and intermittent, 2-7 N). Resumable.")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory (resumed if it exists)")
    p.add_argument("--scenario", metavar="FILE", help="base scenario TOML (default: AA6061, factory noise)")
    p.add_argument("--config", metavar="FILE", help="TOML file with a [dataset] section")
    p.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                   help="e.g. --set dataset.total_s=200 (repeatable)")
    p.add_argument("--total-s", type=float, help="shortcut for --set dataset.total_s=S")
    p.add_argument("--seed", type=int, help="shortcut for --set dataset.seed=N")
    p.add_argument("--workers", type=int, help="shortcut for --set dataset.workers=N")
    p.add_argument("--protocol", choices=PROTOCOLS,
                   help="paper: one setup (the base scenario's units); randomized: tool, disc, mount, mains "
                        "and ambient profile drawn per trial from dataset.tool_units ... (docs/estimator.md)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    overrides = list(a.set)
    for name, value in (("total_s", a.total_s), ("seed", a.seed), ("workers", a.workers)):
        if value is not None:
            overrides.append(f"dataset.{name}={value}")
    if a.protocol is not None:
        overrides.append(f'dataset.protocol="{a.protocol}"')
    from afrg_estimator.dataset import DatasetError

    try:
        settings = load_config(CollectConfig, file=a.config, overrides=overrides).dataset
        summary = collect(a.out, settings, scenario_path=a.scenario, progress=not a.no_progress)
    except (ConfigError, CollectError, DatasetError, OSError) as exc:
        print(f"afrg dataset collect: {exc}", file=sys.stderr)
        return 2
    print(f"{summary['path']}: {summary['trials']} trials ({summary['contact_s']:.0f} s in contact), "
          f"{summary['recorded_now']} recorded now ({summary['recorded_s_now']:.0f} s recorded, "
          f"{summary['sim_s_now']:.0f} s simulated) in {summary['wall_s']:.1f} s wall with "
          f"{summary['workers']} worker(s), {summary['skipped']} already complete")
    return 0


__all__ = ["CollectSettings", "CollectConfig", "TrialSpec", "TrialOutcome", "CollectError", "plan_trials",
           "draw_units", "PROTOCOLS", "TRAINING_UNIT_LIMIT", "UNIT_FIELDS",
           "run_trial", "run_trials", "collect", "main", "SEED_DOMAIN_HELDOUT", "require_ft_sensor"]
