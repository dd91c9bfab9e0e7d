"""``afrg disc``: fit the disc-life tracker's wear model, check it on held-out disc units, and
tell a running cell that its disc was replaced (docs/audio.md, "Disc life").

* ``afrg disc fit --dataset DIR [--dataset DIR2 ...] --out MODEL.json``: per material of the
  collections (``afrg dataset collect``, F/T-controlled, truth logged), the load-torque constant
  from the F/T force times the truth's μ, the wear rate from the truth's sharpness against the
  estimated friction work, μ against sharpness, and the spectral wear indicator (least squares
  on the window features of :mod:`afrg_audio.disc_life`). The simulator's truth is read here and
  when scoring only, never by the tracker.
* ``afrg disc evaluate --units 1000-1009``: per held-out disc unit a fresh realistic SUS304 cell
  grinds fixed points at 4 N (F/T control) until its true sharpness falls below a floor; the
  tracker runs on the audio and the PSD frames; reports the true sharpness when the replace flag
  rose. ``--aluminium DIR`` runs one tracker over every trial of a collection in a row (one disc
  for all of it) and reports whether it ever flagged.
* ``afrg disc replaced`` / ``afrg disc status``: the tracker's queryable on the audio service.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from afrg_shared.cli import Command

#: candidate (band low Hz, band high Hz, sub-block s) of the spectral indicator
BANDS = ((2000.0, 12000.0, 0.001), (4000.0, 8000.0, 0.003), (3000.0, 9000.0, 0.002), (4000.0, 8000.0, 0.005),
         (1500.0, 5000.0, 0.003))
#: sharpness span a collection needs before mu's slope against sharpness is fitted
MIN_SHARPNESS_SPAN = 0.3
#: trials whose truth sharpness falls by less than this (ln) say nothing about the wear rate
MIN_TRIAL_WEAR_LN = 0.02


@dataclass
class TrialSeries:
    """One trial as the tracker sees it, per PSD frame, with the truth beside it (for fitting)."""

    material: str
    peak_hz: np.ndarray
    blocks: np.ndarray  # (frames, hop) audio of each frame's newest hop
    free_hz: float
    dt_s: float
    sample_rate_hz: float
    ft_force_n: np.ndarray  # F/T normal force at each frame
    mu: np.ndarray
    sharpness: np.ndarray
    in_contact: np.ndarray
    disc_radius_m: float


def trial_series(trial, encoder_settings=None, free_speed=None) -> TrialSeries:
    from afrg_audio.encoder import EncoderSettings
    from afrg_audio.free_speed import FreeSpeedSettings
    from afrg_estimator.dataset import trial_frames, trial_free_speed
    from afrg_shared.spectrum import peak_frequencies

    enc = encoder_settings or EncoderSettings(sample_rate_hz=trial.audio_sample_rate_hz)
    fs = free_speed or FreeSpeedSettings(measure=True)
    data = trial_frames(trial, enc)
    hop = enc.hop_samples
    ends = enc.frame_end_samples(trial.audio.size)
    blocks = np.stack([trial.audio[e - hop:e] for e in ends]) if ends.size else np.zeros((0, hop))
    peaks = peak_frequencies(data["frames"], enc.f_start_hz, 1.0 / enc.window_s)
    ref = trial_free_speed(trial, hop, fs)
    sc = trial.metadata.get("scenario", {})
    free_hz = ref.hz if ref is not None else float("nan")
    t = data["frame_times_s"]
    tr = trial.truth

    def at(name: str) -> np.ndarray:
        return np.interp(t, tr["t_s"], tr[name])

    return TrialSeries(material=str(sc.get("material", "")), peak_hz=peaks, blocks=blocks, free_hz=free_hz,
                       dt_s=hop / trial.audio_sample_rate_hz, sample_rate_hz=trial.audio_sample_rate_hz,
                       ft_force_n=np.interp(t, trial.force_t_s, trial.normal_force_n), mu=at("mu"),
                       sharpness=at("sharpness"), in_contact=at("in_contact") > 0.5,
                       disc_radius_m=float(sc.get("geometry", {}).get("disc_radius_m", 0.0)))


def _loaded(series: TrialSeries, contact_drop: float) -> tuple[np.ndarray, np.ndarray]:
    drop = (series.free_hz - series.peak_hz) / series.free_hz
    return drop, (drop > contact_drop) & series.in_contact


def fit_material(series: Sequence[TrialSeries], settings=None) -> "MaterialWear":  # noqa: F821
    """The wear model of one material from its trials (see the module docstring)."""
    from afrg_audio.disc_life import DiscLifeSettings, MaterialWear

    st = settings or DiscLifeSettings()
    series = [s for s in series if math.isfinite(s.free_hz)]
    if not series:
        raise ValueError("no trial with a measured free speed")
    # 1. load torque per relative speed drop: tau = F_t r = mu F_n r (F/T force, truth mu)
    num = den = 0.0
    for s in series:
        drop, on = _loaded(s, st.contact_drop)
        tau = s.mu[on] * s.ft_force_n[on] * s.disc_radius_m
        num += float(tau @ drop[on])
        den += float(drop[on] @ drop[on])
    k = num / den
    # 2. wear rate: ln(s_end / s_start) = -W / W_wear, W the estimated work in the trial
    works, lns = [], []
    for s in series:
        drop, on = _loaded(s, st.contact_drop)
        works.append(float(np.sum(k * drop[on] * 2 * np.pi * s.peak_hz[on])) * s.dt_s)
        lns.append(math.log(s.sharpness[-1] / s.sharpness[0]))
    works, lns = np.array(works), np.array(lns)
    theta = float(-(works @ lns) / (works @ works))
    informative = lns < -MIN_TRIAL_WEAR_LN
    per_trial = -works[informative] / lns[informative]
    rel_sigma = float(np.std(np.log(per_trial))) if per_trial.size >= 3 else 0.3
    # 3. mu against sharpness over the loaded frames
    ss = np.concatenate([s.sharpness[_loaded(s, st.contact_drop)[1]] for s in series])
    mus = np.concatenate([s.mu[_loaded(s, st.contact_drop)[1]] for s in series])
    # (a collection whose discs stayed sharp cannot tell the slope: mu is then taken constant)
    b, a = np.polyfit(ss, mus, 1) if np.ptp(ss) >= MIN_SHARPNESS_SPAN else (0.0, float(np.mean(mus)))
    # 4. the spectral indicator: window features -> ln s (truth), least squares, on the band and
    # sub-block length (of BANDS) that explains the most
    best = (-math.inf, (), 1.0, BANDS[0], 0)
    for band_spec in BANDS:
        coef, sigma, r2, n = _fit_indicator(series, st, *band_spec)
        if r2 > best[0]:
            best = (r2, coef, sigma, band_spec, n)
    r2, coef, sigma, (lo, hi, sub), n_windows = best
    return MaterialWear(torque_k_nm=float(k), wear_work_j=1.0 / theta, wear_work_rel_sigma=rel_sigma,
                        mu_new=float(a + b), mu_worn=float(a), band_lo_hz=lo, band_hi_hz=hi, sub_block_s=sub,
                        indicator_coef=coef, indicator_sigma=sigma, indicator_r2=float(max(r2, 0.0)),
                        fit={"trials": len(series), "indicator_windows": n_windows,
                             "informative_trials": int(informative.sum()),
                             "per_trial_wear_work_j": [round(float(v), 1) for v in per_trial]})


def _fit_indicator(series: Sequence[TrialSeries], st, lo_hz: float, hi_hz: float, sub_s: float):
    """(coefficients, residual std, R², windows) of ln s on the window features in one band."""
    from afrg_audio.disc_life import BandEnvelope, window_features

    band = BandEnvelope(series[0].sample_rate_hz, lo_hz, hi_hz, sub_s)
    feats, ys = [], []
    for s in series:
        drop, on = _loaded(s, st.contact_drop)
        window_n = int(round(st.window_s / s.dt_s))
        idx = np.flatnonzero(on)
        for j in range(0, idx.size - window_n + 1, window_n):
            sel = idx[j:j + window_n]
            e = np.concatenate([band.energies(s.blocks[i]) for i in sel])
            feats.append(window_features(e, drop[sel]))
            ys.append(float(np.log(np.mean(s.sharpness[sel]))))
    if len(ys) < 10:
        return (), 1.0, 0.0, len(ys)
    x = np.column_stack([np.ones(len(ys)), np.array(feats)])
    y = np.array(ys)
    c, *_ = np.linalg.lstsq(x, y, rcond=None)
    res = y - x @ c
    var = float(np.var(y))
    r2 = 1.0 - float(np.var(res)) / var if var > 1e-12 else 0.0
    return tuple(float(v) for v in c), float(np.std(res)), r2, len(ys)


def fit(datasets: Iterable[str | Path], settings=None, progress=None) -> "WearModel":  # noqa: F821
    from afrg_audio.disc_life import WearModel
    from afrg_estimator.dataset import iter_trials

    by_material: dict[str, list[TrialSeries]] = {}
    for d in datasets:
        for trial in iter_trials(d):
            s = trial_series(trial)
            by_material.setdefault(s.material, []).append(s)
            if progress:
                progress(trial.name)
    return WearModel({m: fit_material(v, settings) for m, v in by_material.items()})


# ---------------------------------------------------------------------------------- evaluation


def run_tracker(series: TrialSeries, tracker) -> list:
    """The tracker over one recorded trial (it keeps its state: call again for the next trial)."""
    out = []
    for i in range(series.peak_hz.size):
        tracker.step(i, i * series.dt_s, float(series.peak_hz[i]), series.blocks[i], series.free_hz)
        out.append(tracker.last)
    return out


def evaluate_unit(disc_unit: int, settings, wear, *, scenario: str, force_n: float = 4.0, trial_s: float = 25.0,
                  floor_sharpness: float = 0.25, max_trials: int = 12, seed: int = 0,
                  stop_at_alert: bool = False) -> dict:
    """One held-out disc unit on a fresh cell: fixed points at ``force_n`` under F/T control until
    the true sharpness is below ``floor_sharpness`` (or, with ``stop_at_alert``, the job in which
    the replace flag rose has ended); the tracker runs on the audio alone."""
    import dataclasses

    from afrg_audio.disc_life import DiscLifeTracker
    from afrg_audio.encoder import EncoderSettings
    from afrg_audio.free_speed import FreeSpeedSettings, FreeSpeedTracker
    from afrg_audio.stream import AudioBlock, PsdStream
    from afrg_controller.config import ControllerSettings
    from afrg_controller.controller import Controller
    from afrg_robot_sim.cell import SimulatedCell, load_scenario
    from afrg_shared.messages import JobRequest
    from afrg_shared.spectrum import peak_frequency

    from .collect import edge_range_m

    base = load_scenario(scenario)
    sc = dataclasses.replace(base, disc_unit=int(disc_unit), seed=int(seed) + int(disc_unit))
    rate = 100.0
    cell = SimulatedCell(sc, control_rate_hz=rate)
    ctl = Controller(ControllerSettings(feedback="ft"), rate)
    enc = EncoderSettings(sample_rate_hz=cell.sample_rate_hz)
    free_speed = FreeSpeedTracker(FreeSpeedSettings(measure=True), cell.sample_rate_hz)
    stream = PsdStream(enc)
    tracker = DiscLifeTracker(settings, wear, cell.sample_rate_hz)
    lo, hi = edge_range_m(sc.geometry, 0.004)
    pts = np.linspace(lo, hi, max_trials)
    obs = cell.reset()
    alert = None
    sharp_log = []
    trace: list[tuple[float, float]] = []  # (life used, true sharpness) every 10 ticks in a job
    state = "?"
    for k, p in enumerate(pts):
        req = JobRequest(seq=k, t=obs.t, action="start", job_id=f"u{disc_unit}-{k}", job="fixed-point",
                         target_force_n=force_n, points_m=np.array([p]), duration_s=trial_s)
        for _ in range(200):  # idle between jobs: the tool spins free (the free-speed reference)
            obs = _tick(cell, ctl, obs, stream, free_speed, tracker, peak_frequency, AudioBlock, np.zeros(6))
        status = ctl.start_job(req, obs.t)
        if status.state == "refused":
            raise RuntimeError(f"unit {disc_unit}: refused: {status.reason}")
        while ctl.busy:
            out = ctl.step(obs.t)
            for ev in ctl.drain_events():
                state = ev.state
            obs = _tick(cell, ctl, obs, stream, free_speed, tracker, peak_frequency, AudioBlock, out.dq_rad_s)
            tr = obs.values()["truth"]
            sharp_log.append(tr["sharpness"])
            if obs.tick % 10 == 0 and tracker.last is not None:
                trace.append((round(tracker.last.life_used, 5), round(float(tr["sharpness"]), 5)))
            if alert is None and tracker.replace:
                alert = {"t_s": obs.t, "true_sharpness": tr["sharpness"], "work_j": tracker.work_j,
                         "trial": k}
        if sharp_log and sharp_log[-1] < floor_sharpness or (stop_at_alert and alert is not None):
            break
    est = tracker.last
    return {"disc_unit": int(disc_unit), "alert": alert, "final_true_sharpness": float(sharp_log[-1]),
            "final_predicted_sharpness": est.sharpness if est else math.nan,
            "work_j": tracker.work_j, "spectral_windows": tracker.windows, "last_job_state": state,
            "wear_work_j_posterior": 1.0 / tracker.theta, "trace": trace,
            "alert_before_end": alert is not None and alert["true_sharpness"] >= settings.end_sharpness}


def _tick(cell, ctl, obs, stream, free_speed, tracker, peak_frequency, AudioBlock, dq):
    obs = cell.step(dq)
    r = obs.values()
    ctl.update_robot_state(obs.t, r["q"], r["dq"])
    ctl.update_feedback(obs.t, r["normal_force"])
    ctl.update_measured_force(obs.t, r["normal_force"])
    free_speed.feed(r["samples"], ctl.phase not in ("contact", "grind", "retract") if ctl.busy else True)
    block = AudioBlock(start_sample=r["start_sample"], samples=r["samples"], sample_rate_hz=int(r["fs"]),
                       t=r["audio_t"], tick=obs.tick)
    frames = stream.push(block)
    ref = free_speed.reference
    enc = stream.settings
    for fr in frames:
        peak = peak_frequency(fr.psd, enc.f_start_hz, 1.0 / enc.window_s)
        tracker.step(obs.tick, obs.t, peak, r["samples"], ref.hz if ref else None)
    return obs


def evaluate_units(units: Sequence[int], settings, wear, *, scenario: str, progress=None, **kw) -> dict:
    rows = []
    for u in units:
        rows.append(evaluate_unit(u, settings, wear, scenario=scenario, **kw))
        if progress:
            progress(rows[-1])
    hits = sum(r["alert_before_end"] for r in rows)
    return {"units": rows, "alerts_before_end": hits, "n_units": len(rows),
            "alert_sharpness": [r["alert"]["true_sharpness"] if r["alert"] else None for r in rows]}


def aluminium_check(dataset: str | Path, settings, wear) -> dict:
    """One tracker over every trial of ``dataset`` in a row (one disc for the whole collection)."""
    from afrg_audio.disc_life import DiscLifeTracker
    from afrg_estimator.dataset import iter_trials

    tracker = None
    contact_s = 0.0
    flagged_at = None
    for trial in iter_trials(dataset):
        s = trial_series(trial)
        if tracker is None:
            tracker = DiscLifeTracker(settings, wear, s.sample_rate_hz)
        run_tracker(s, tracker)
        contact_s += float(np.sum(s.in_contact)) * s.dt_s
        if tracker.replace and flagged_at is None:
            flagged_at = contact_s
    est = tracker.last
    return {"contact_s": contact_s, "flagged": tracker.replace, "flagged_after_contact_s": flagged_at,
            "life_used": est.life_used, "work_j": tracker.work_j, "predicted_sharpness": est.sharpness}


def parse_units(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


# ---------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="afrg disc", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="fit the wear model from F/T-labelled collections")
    f.add_argument("--dataset", action="append", required=True, metavar="DIR")
    f.add_argument("--out", required=True, metavar="MODEL.json")
    e = sub.add_parser("evaluate", help="held-out disc units and/or an aluminium collection")
    e.add_argument("--model", default="", metavar="MODEL.json")
    e.add_argument("--units", default="1000-1009")
    e.add_argument("--scenario", default="sus304_realistic.toml")
    e.add_argument("--aluminium", metavar="DIR", help="an AA6061 collection: the tracker must never flag on it")
    e.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="audio.disc_life.* overrides")
    e.add_argument("--json", metavar="FILE")
    for name, what in (("replaced", "reset the running tracker: a new disc is on"), ("status", "its state")):
        q = sub.add_parser(name, help=what)
        q.add_argument("--config", metavar="FILE")
        q.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[])
        q.add_argument("--cell")
        q.add_argument("--connect", metavar="ENDPOINT", action="append")
        q.add_argument("--listen", metavar="ENDPOINT", action="append")
        q.add_argument("--timeout-s", type=float, default=5.0)
    a = p.parse_args(argv)
    if a.cmd == "fit":
        model = fit(a.dataset, progress=lambda name: print(f"  {name}", file=sys.stderr))
        model.save(a.out)
        for m, w in model.materials.items():
            print(f"{m}: k_tau {w.torque_k_nm:.4f} N·m, W_wear {w.wear_work_j:.0f} J (unit spread "
                  f"{w.wear_work_rel_sigma:.2f}), mu {w.mu_new:.3f} -> {w.mu_worn:.3f}, indicator R² "
                  f"{w.indicator_r2:.2f} (sigma {w.indicator_sigma:.3f}, {w.fit['indicator_windows']} windows)")
        return 0
    if a.cmd == "evaluate":
        return _evaluate(a)
    return _query(a)


def _settings(model: str, overrides: Sequence[str]):
    from afrg_audio.config import AudioServiceConfig

    cfg = _load_audio(AudioServiceConfig, [f'audio.disc_life.model="{model}"'] if model else [], overrides)
    return cfg.audio.disc_life


def _load_audio(cls, base: list[str], overrides: Sequence[str]):
    from afrg_shared.config import load_config

    return load_config(cls, overrides=[*base, *overrides])


def _evaluate(a) -> int:
    from afrg_audio.disc_life import load_wear_model

    from .experiments import scenario_path

    st = _settings(a.model, a.set)
    model = load_wear_model(st)
    report: dict = {"settings": {"end_sharpness": st.end_sharpness, "replace_at_life": st.replace_at_life}}
    units = parse_units(a.units) if a.units else []
    if units:
        def show(r):
            al = r["alert"]
            print(f"disc {r['disc_unit']}: alert at true sharpness "
                  f"{al['true_sharpness']:.3f} (work {al['work_j']:.0f} J)" if al else
                  f"disc {r['disc_unit']}: no alert (final true sharpness {r['final_true_sharpness']:.3f})",
                  file=sys.stderr)
        report["sus304"] = evaluate_units(units, st, model.material("sus304"), scenario=scenario_path(a.scenario),
                                          progress=show)
        r = report["sus304"]
        print(f"SUS304 held-out units: alert before sharpness {st.end_sharpness} on {r['alerts_before_end']} of "
              f"{r['n_units']}")
    if a.aluminium:
        import dataclasses

        al = aluminium_check(a.aluminium, dataclasses.replace(st, material="aa6061"), model.material("aa6061"))
        report["aa6061"] = al
        print(f"AA6061 collection ({al['contact_s']:.0f} s in contact, one disc): flagged {al['flagged']}, "
              f"life used {al['life_used']:.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2, default=float))
    return 0


def query_disc(session, keys, command: str, timeout_s: float = 5.0):
    """Ask the audio service's disc-life tracker (``replaced`` or ``status``); its DiscState, or
    None when nothing answered."""
    from afrg_shared.messages import DiscState

    for reply in session.get(keys.tool_disc_control, payload=command.encode(), timeout=timeout_s):
        if reply.ok is not None:
            return DiscState.decode(reply.ok.payload.to_bytes())
        raise RuntimeError(f"the tracker refused {command!r}: {reply.err.payload.to_bytes().decode('utf-8', 'replace')}")
    return None


def _query(a) -> int:
    from afrg_shared.cli import config_from_args
    from afrg_shared.config import RuntimeSettings
    from afrg_shared.keys import CellKeys
    from afrg_shared.session import open_session

    settings = config_from_args(RuntimeSettings, a)
    keys = CellKeys(settings.cell)
    with open_session(settings.zenoh) as session:
        st = query_disc(session, keys, a.cmd, a.timeout_s)
    if st is None:
        print(f"afrg disc {a.cmd}: no reply on {keys.tool_disc_control} (is the audio service running with "
              "audio.disc_life.enabled = true?)", file=sys.stderr)
        return 1
    print(f"disc ({st.material}): life used {st.life_used:.3f}, predicted sharpness {st.sharpness:.3f}, mu "
          f"{st.mu_predicted:.3f} (new {st.mu_new:.3f}), friction work {st.friction_work_j:.0f} J, "
          f"replace {'yes' if st.replace else 'no'}")
    return 0


COMMAND = Command("disc life: fit the wear model, evaluate it, tell a cell its disc was replaced", main)
