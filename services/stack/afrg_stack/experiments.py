"""``afrg experiment NAME --out DIR``: the paper's three experiments on the simulated cell.

``force-estimation``, ``force-control``, ``wear`` or ``all`` (each into ``DIR/<name>/``). Every
experiment is a list of cell runs (:class:`afrg_stack.cellrun.CellRunSpec`: a fresh simulated
cell with its scenario and seed, the feedback source, the jobs), run on the real stack (default:
router + services as processes over Zenoh, lock-step) or ``--in-process`` (the same cores
composed directly; same numbers for the same seed, see docs/experiments.md). Each writes
``metrics.json``, PNG figures in the manner of the paper's and ``report.md`` (our numbers
beside the paper's, with the command and seed). Metrics come from
:mod:`afrg_shared.metrics`; nothing here knows the paper's results except the report's
"paper" column.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from afrg_shared.cli import Command
from afrg_shared.config import ConfigError, load_config, section, setting, to_dict
from afrg_shared.messages import JobRequest
from afrg_shared.metrics import force_metrics, line_residual_mm, linearity_r2, rmse

from .cellrun import CellRunSpec, RunRecord, run_in_process, run_on_stack
from .recorder import PassWindow, metrics_settle_s, pass_windows

EXPERIMENTS = ("force-estimation", "force-control", "wear")
#: the wear experiment's methods: the feedback each uses
WEAR_METHODS = ("ft", "acoustic", "baseline", "regulate_force")
WEAR_LABELS = {"ft": "F/T feedback", "acoustic": "AFRG (acoustic, regulate = removal)", "baseline": "baseline",
               "regulate_force": "AFRG, regulate = force (disc-life μ)"}
WEAR_FEEDBACK = {"ft": "ft", "acoustic": "acoustic", "baseline": "baseline", "regulate_force": "acoustic"}

#: the paper's figures (Zhang et al., ICRA 2026, "Experimental Results"), for the report only
PAPER = {
    "force-estimation": {"rmse_n": 0.23, "n_pairs": 13813},
    "force-control": {"steady_state_error_n": 0.05, "force_std_n": 0.07},
    "wear": {"ft_depth_spread_mm": 0.38, "afrg_depth_spread_mm": 0.09, "spread_ratio": 4.0},
}


# ============================================================================ settings


@dataclass(frozen=True)
class ForceEstimationSettings:
    targets_n: tuple[float, ...] = setting((2.0, 3.0, 4.0), lo=0.6, hi=6.5, help="paper: 2, 3, 4 N")
    points_per_level: int = setting(4, lo=1, hi=20, help="fixed-point trials per level (paper: several)")
    point_s: float = setting(10.0, lo=0.5, hi=600.0, help="fixed-point trial length (paper 10 s)")
    line_s: float = setting(90.0, lo=0.0, hi=900.0, help="line duration per level (paper 90 s; 0 = none)")
    scenario: str = setting("aa6061_factory.toml", help="scenario file (name in the robot_sim scenarios or a path)")


@dataclass(frozen=True)
class ForceControlSettings:
    targets_n: tuple[float, ...] = setting((3.0, 4.0), lo=0.6, hi=6.5, help="paper: 3 and 4 N")
    feedbacks: tuple[str, ...] = setting(("acoustic", "ft", "baseline"), choices=("acoustic", "ft", "baseline"))
    line_s: float = setting(60.0, lo=1.0, hi=900.0, help="line duration: the whole edge at length / line_s")
    scenario: str = setting("aa6061_factory.toml")


@dataclass(frozen=True)
class WearSettings:
    target_n: float = setting(4.0, lo=0.6, hi=6.5, help="paper: 4 N")
    trials: int = setting(5, lo=2, hi=20, help="fixed-point trials per disc (paper 5)")
    trial_s: float = setting(30.0, lo=0.5, hi=600.0, help="trial length (paper 30 s)")
    repetitions: int = setting(3, lo=1, hi=20, help="new discs per method (paper 3)")
    methods: tuple[str, ...] = setting(("ft", "acoustic", "regulate_force"), choices=WEAR_METHODS,
                                       help="ft, acoustic (AFRG, controller.regulate = removal), regulate_force "
                                            "(AFRG with the disc-life tracker and controller.regulate = force)")
    scenario: str = setting("sus304_new_disc.toml")
    disc_model: str = setting("disc_wear_deterministic.json",
                              help="regulate_force: the disc-life wear model (a path, or a file of "
                                   "afrg_audio/models); the default is fitted on the deterministic SUS304 cell")


@dataclass(frozen=True)
class ExperimentSettings:
    point_margin_m: float = setting(0.004, lo=0.001, hi=0.05, help="points keep this far from the edge ends")
    control_rate_hz: float = setting(100.0, lo=10.0, hi=1000.0)


@dataclass(frozen=True)
class ExperimentConfig:
    experiment: ExperimentSettings = section(ExperimentSettings)
    force_estimation: ForceEstimationSettings = section(ForceEstimationSettings)
    force_control: ForceControlSettings = section(ForceControlSettings)
    wear: WearSettings = section(WearSettings)


def scenario_path(name: str) -> str:
    """A scenario file: a path, or the name of one of robot_sim's ready scenarios."""
    p = Path(name)
    if p.is_file():
        return str(p)
    import afrg_robot_sim

    ready = Path(afrg_robot_sim.__file__).resolve().parents[1] / "scenarios" / name
    if ready.is_file():
        return str(ready)
    raise ConfigError(f"scenario {name!r} is neither a file nor one of {ready.parent}/*.toml")


def _geometry(scenario: str):
    from afrg_robot_sim.cell import load_scenario

    return load_scenario(scenario).geometry


def edge_range_m(geometry, margin_m: float) -> tuple[float, float]:
    """Points a job may grind at (m from the edge start), ``margin_m`` inside the ends."""
    half = 0.5 * geometry.disc_thickness_m
    return half + margin_m, geometry.workpiece_length_m - half - margin_m


def spread_points(lo: float, hi: float, n: int, stagger: float = 0.0) -> list[float]:
    return [round(float(lo + (hi - lo) * (i + 0.5 + stagger) / n), 6) for i in range(n)]


# ============================================================================ plans


def _request(job_id: str, **kw) -> JobRequest:
    if "points_m" in kw:
        kw["points_m"] = np.asarray(kw["points_m"], dtype=float)
    return JobRequest(seq=1, t=0.0, action="start", job_id=job_id, **kw)


def plan_force_estimation(cfg: ExperimentConfig, seed: int, model: str) -> list[CellRunSpec]:
    s = cfg.force_estimation
    scen = scenario_path(s.scenario)
    lo, hi = edge_range_m(_geometry(scen), cfg.experiment.point_margin_m)
    specs = []
    for i, target in enumerate(s.targets_n):
        jobs = []
        if s.line_s > 0:  # the line first: the fixed points then start on its (flat) ground surface
            jobs.append(_request(f"fe-{target:g}N-line", job="line", target_force_n=float(target),
                                 points_m=[lo], length_m=round(hi - lo, 6), feed_rate_m_s=(hi - lo) / s.line_s))
        pts = spread_points(lo, hi, s.points_per_level, stagger=0.25 * i / len(s.targets_n))
        jobs.append(_request(f"fe-{target:g}N-points", job="trials", target_force_n=float(target), points_m=pts,
                             duration_s=s.point_s, repetitions=1))
        specs.append(CellRunSpec(f"force-estimation-{target:g}N", scen, seed + i, "ft", tuple(jobs), model,
                                 estimators=("psdregnet", "baseline"), control_rate_hz=cfg.experiment.control_rate_hz))
    return specs


def plan_force_control(cfg: ExperimentConfig, seed: int, model: str) -> list[CellRunSpec]:
    s = cfg.force_control
    scen = scenario_path(s.scenario)
    lo, hi = edge_range_m(_geometry(scen), cfg.experiment.point_margin_m)
    specs = []
    for i, target in enumerate(s.targets_n):
        for feedback in s.feedbacks:
            job = _request(f"fc-{target:g}N-{feedback}", job="line", target_force_n=float(target), points_m=[lo],
                           length_m=round(hi - lo, 6), feed_rate_m_s=(hi - lo) / s.line_s)
            # the same seed for every feedback of a target: the same cell, only the loop differs
            specs.append(CellRunSpec(f"force-control-{target:g}N-{feedback}", scen, seed + i, feedback, (job,), model,
                                     control_rate_hz=cfg.experiment.control_rate_hz))
    return specs


def disc_model_path(name: str) -> str:
    """A disc-life wear model: a path, or the name of one of afrg_audio's shipped models."""
    p = Path(name)
    if p.is_file():
        return str(p)
    from afrg_audio.disc_life import default_model_path

    ready = default_model_path().parent / name
    if ready.is_file():
        return str(ready)
    raise ConfigError(f"disc model {name!r} is neither a file nor one of {ready.parent}/*.json")


def plan_wear(cfg: ExperimentConfig, seed: int, model: str) -> list[CellRunSpec]:
    s = cfg.wear
    scen = scenario_path(s.scenario)
    lo, hi = edge_range_m(_geometry(scen), cfg.experiment.point_margin_m)
    pts = spread_points(lo, hi, s.trials)
    material = _scenario_material(scen)
    specs = []
    for method in s.methods:
        audio, controller = (), ()
        if method == "regulate_force":
            audio = ("audio.disc_life.enabled=true", f'audio.disc_life.model="{disc_model_path(s.disc_model)}"',
                     f'audio.disc_life.material="{material}"')
            controller = ('controller.regulate="force"',)
        for rep in range(s.repetitions):
            job = _request(f"wear-{method}-{rep}", job="trials", target_force_n=s.target_n, points_m=pts,
                           duration_s=s.trial_s, repetitions=1)
            # repetition r of every method uses seed + r: F/T and AFRG meet the same cells
            specs.append(CellRunSpec(f"wear-{method}-rep{rep}", scen, seed + rep, WEAR_FEEDBACK[method], (job,), model,
                                     control_rate_hz=cfg.experiment.control_rate_hz, audio_overrides=audio,
                                     controller_overrides=controller))
    return specs


def _scenario_material(scenario: str) -> str:
    from afrg_robot_sim.cell import load_scenario

    return load_scenario(scenario).material


def wear_method(spec: CellRunSpec) -> str:
    """The wear method of a cell run (its name is ``wear-<method>-rep<r>``)."""
    return spec.name.split("-")[1]


#: supplementary steady-state window of the force-control report: from 3 s after contact
LATE_SETTLE_S = 3.0

PLANS = {"force-estimation": plan_force_estimation, "force-control": plan_force_control, "wear": plan_wear}


# ============================================================================ analysis helpers


def _shown_path(path: str | None) -> str | None:
    """``path`` relative to the working directory when inside it: reports committed to the
    repository must not carry one machine's absolute paths."""
    if not path:
        return path
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def in_windows(t: np.ndarray, windows: Sequence[PassWindow]) -> np.ndarray:
    mask = np.zeros(t.shape, dtype=bool)
    for w in windows:
        mask |= (t >= w.contact_s) & (t < w.end_s)
    return mask


def window_mean(t: np.ndarray, y: np.ndarray, a: float, b: float) -> float:
    m = (t >= a) & (t < b) & np.isfinite(y)
    return float(np.mean(y[m])) if m.any() else float("nan")


def depth_at(record: RunRecord, point_m: float, geometry) -> float:
    """Deepest cut within the disc's width of an edge point (mm)."""
    x_mm = (geometry.workpiece_start_x_m + point_m) * 1e3
    half = 0.5 * geometry.disc_thickness_m * 1e3 + 0.2
    m = np.abs(record.depth_x_mm - x_mm) <= half
    return float(record.depth_mm[m].max()) if m.any() else float("nan")


def _finite(d):
    """JSON-ready: NaN/Inf -> None, numpy -> python."""
    if isinstance(d, dict):
        return {str(k): _finite(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_finite(v) for v in d]
    if isinstance(d, (np.floating, float)):
        return float(d) if math.isfinite(d) else None
    if isinstance(d, np.integer):
        return int(d)
    return d


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ============================================================================ force estimation


def analyze_force_estimation(records: list[RunRecord], cfg: ExperimentConfig) -> dict:
    levels = {}
    all_pairs = {"psdregnet": ([], []), "baseline": ([], [])}
    for rec in records:
        target = rec.spec.jobs[0].target_force_n
        lvl: dict = {"seed": rec.spec.seed}
        for kind in ("psdregnet", "baseline"):
            est = rec.estimates[kind]
            for part in ("line", "points"):
                jobs = [j for j in rec.spec.jobs if j.job_id.endswith(part)]
                wins = [w for j in jobs for w in pass_windows(rec.statuses, j.job_id)]
                m = in_windows(rec.t_s, wins) & np.isfinite(rec.measured_n) & np.isfinite(est)
                prefix = "" if kind == "psdregnet" else "baseline_"
                lvl[f"{prefix}{part}_rmse_n"] = rmse(est[m], rec.measured_n[m]) if m.any() else float("nan")
            wins = [w for j in rec.spec.jobs for w in pass_windows(rec.statuses, j.job_id)]
            m = in_windows(rec.t_s, wins) & np.isfinite(rec.measured_n) & np.isfinite(est)
            prefix = "" if kind == "psdregnet" else "baseline_"
            lvl[f"{prefix}rmse_n"] = rmse(est[m], rec.measured_n[m])
            lvl[f"{prefix}n_pairs"] = int(m.sum())
            lvl[f"{prefix}bias_n"] = float(np.mean(est[m] - rec.measured_n[m])) if m.any() else float("nan")
            all_pairs[kind][0].append(est[m])
            all_pairs[kind][1].append(rec.measured_n[m])
        lvl["passes"] = sum(len(pass_windows(rec.statuses, j.job_id)) for j in rec.spec.jobs)
        lvl["jobs_done"] = all(rec.final_status(j.job_id) is not None and rec.final_status(j.job_id).state == "done"
                               for j in rec.spec.jobs)
        levels[f"{target:g}"] = lvl
    cat = {k: (np.concatenate(v[0]), np.concatenate(v[1])) for k, v in all_pairs.items()}
    e, m = cat["psdregnet"]
    be, bm = cat["baseline"]
    return {
        "rmse_n": rmse(e, m), "baseline_rmse_n": rmse(be, bm), "n_pairs": int(e.size),
        "baseline_n_pairs": int(be.size), "mae_n": float(np.mean(np.abs(e - m))) if e.size else float("nan"),
        "bias_n": float(np.mean(e - m)) if e.size else float("nan"),
        "baseline_mae_n": float(np.mean(np.abs(be - bm))) if be.size else float("nan"),
        "per_level": levels,
    }, cat


def plot_estimation(cat: dict, metrics: dict, out: Path) -> list[str]:
    plt = _plt()
    files = []
    for kind, label in (("psdregnet", "PSDRegNet (AFRG)"), ("baseline", "peak-tracking baseline")):
        est, meas = cat[kind]
        if est.size == 0:
            continue
        res = est - meas
        fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), constrained_layout=True)
        bins = np.linspace(min(meas.min(), est.min()), max(meas.max(), est.max()), 60)
        axes[0].hist(meas, bins=bins, alpha=0.55, label="measured (F/T)", density=True)
        axes[0].hist(est, bins=bins, alpha=0.55, label="estimated", density=True)
        axes[0].set_xlabel("normal force (N)")
        axes[0].set_ylabel("density")
        axes[0].set_title("(a) distributions")
        axes[0].legend(fontsize=8)
        sd = float(np.std(res))
        axes[1].hist(res, bins=60, density=True, color="tab:gray")
        xs = np.linspace(res.min(), res.max(), 200)
        axes[1].plot(xs, np.exp(-0.5 * ((xs - res.mean()) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), "k--",
                     lw=1, label=f"normal, mean {res.mean():.3f}, sd {sd:.3f} N")
        axes[1].set_xlabel("residual estimate - measured (N)")
        axes[1].set_title("(b) residuals")
        axes[1].legend(fontsize=8)
        out_mask = np.abs(res - res.mean()) > 3 * sd
        axes[2].scatter(meas[~out_mask], est[~out_mask], s=2, alpha=0.3, label="pairs")
        axes[2].scatter(meas[out_mask], est[out_mask], s=4, color="tab:orange", label="outliers (> 3 sd)")
        lim = [bins[0], bins[-1]]
        axes[2].plot(lim, lim, "k-", lw=0.8, label="x = y")
        axes[2].set_xlabel("measured (N)")
        axes[2].set_ylabel("estimated (N)")
        axes[2].set_title(f"(c) RMSE {rmse(est, meas):.3f} N over {est.size} pairs")
        axes[2].legend(fontsize=8, loc="upper left")
        fig.suptitle(f"Force estimation, {label}, F/T-controlled trials")
        name = "estimation.png" if kind == "psdregnet" else "estimation_baseline.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)
    return files


def plot_estimation_traces(records: list[RunRecord], out: Path) -> str:
    plt = _plt()
    fig, axes = plt.subplots(len(records), 1, figsize=(12, 3.0 * len(records)), constrained_layout=True,
                             squeeze=False)
    for ax, rec in zip(axes[:, 0], records):
        ax.plot(rec.t_s, rec.measured_n, lw=0.5, label="measured (F/T)", color="0.4")
        ax.plot(rec.t_s, rec.estimates["psdregnet"], lw=0.7, label="PSDRegNet")
        ax.plot(rec.t_s, rec.estimates["baseline"], lw=0.5, alpha=0.7, label="baseline")
        for j in rec.spec.jobs:
            for w in pass_windows(rec.statuses, j.job_id):
                ax.axvspan(w.contact_s, w.end_s, color="0.93", zorder=0)
        ax.set_ylabel("F_n (N)")
        ax.set_title(f"{rec.spec.jobs[0].target_force_n:g} N: line, then fixed points (grey: in contact)")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.savefig(out / "estimation_traces.png", dpi=100)
    plt.close(fig)
    return "estimation_traces.png"


# ============================================================================ force control


def _line_depth(rec: RunRecord, job: JobRequest, window: PassWindow, geometry, settle_s: float = 1.0) -> dict:
    """Depth profile of the steady part of a line: from where the tool was ``settle_s`` after the
    grind phase began to the line's end minus the disc's half width."""
    x0 = geometry.workpiece_start_x_m + float(job.points_m[0])
    grind = window.grind_s if math.isfinite(window.grind_s) else window.contact_s
    a = (x0 + job.feed_rate_m_s * settle_s) * 1e3
    b = (x0 + min(job.length_m, job.feed_rate_m_s * (window.end_s - grind)) - 0.5 * geometry.disc_thickness_m) * 1e3
    m = (rec.depth_x_mm >= a) & (rec.depth_x_mm <= b)
    x, d = rec.depth_x_mm[m], rec.depth_mm[m]
    if x.size < 3:
        return {"depth_mean_mm": float("nan"), "depth_linearity_r2": float("nan"),
                "depth_line_residual_mm": float("nan"), "depth_slope_mm_per_100mm": float("nan"),
                "depth_range_mm": float("nan")}
    slope = float(np.polyfit(x, d, 1)[0]) * 100.0
    return {"depth_mean_mm": float(d.mean()), "depth_linearity_r2": linearity_r2(x, d),
            "depth_line_residual_mm": line_residual_mm(x, d), "depth_slope_mm_per_100mm": slope,
            "depth_range_mm": float(d.max() - d.min()), "depth_window_mm": [float(a), float(b)]}


def analyze_force_control(records: list[RunRecord], cfg: ExperimentConfig) -> dict:
    geometry = _geometry(records[0].spec.scenario_path)
    settle = metrics_settle_s()
    per_target: dict = {}
    for rec in records:
        job = rec.spec.jobs[0]
        wins = pass_windows(rec.statuses, job.job_id)
        final = rec.final_status(job.job_id)
        row: dict = {"job_state": final.state if final else "unknown", "seed": rec.spec.seed}
        if wins:
            w = wins[0]
            have = np.isfinite(rec.measured_n)
            step = force_metrics(rec.t_s[have], rec.measured_n[have], job.target_force_n, settle_s=settle,
                                 start_s=w.contact_s, end_s=w.end_s,
                                 transient_start_s=w.approach_s)
            row.update({k: step[k] for k in ("steady_state_error_n", "force_std_n", "rise_time_s", "overshoot_pct",
                                             "mean_force_n", "max_force_n", "window_s")})
            # the same figures with a longer settle: a slower rise (acoustic) otherwise counts in the std
            late = force_metrics(rec.t_s[have], rec.measured_n[have], job.target_force_n, settle_s=LATE_SETTLE_S,
                                 start_s=w.contact_s, end_s=w.end_s)
            row["steady_state_error_after_3s_n"] = late["steady_state_error_n"]
            row["force_std_after_3s_n"] = late["force_std_n"]
            true = force_metrics(rec.t_s, rec.fn_true_n, job.target_force_n, settle_s=settle, start_s=w.contact_s,
                                 end_s=w.end_s)
            row["true_steady_state_error_n"] = true["steady_state_error_n"]
            row["true_force_std_n"] = true["force_std_n"]
            fb = rec.estimates.get({"acoustic": "psdregnet", "baseline": "baseline"}.get(rec.spec.feedback, ""))
            if fb is not None:
                m = in_windows(rec.t_s, [w]) & np.isfinite(fb) & have
                row["estimate_rmse_n"] = rmse(fb[m], rec.measured_n[m]) if m.any() else float("nan")
            row["contact_s"], row["end_s"] = w.contact_s, w.end_s
            row.update(_line_depth(rec, job, w, geometry))
        per_target.setdefault(f"{job.target_force_n:g}", {})[rec.spec.feedback] = row
    return {"per_target": per_target, "feed_rate_m_s": records[0].spec.jobs[0].feed_rate_m_s,
            "line_length_m": records[0].spec.jobs[0].length_m}


def plot_force_control(records: list[RunRecord], metrics: dict, out: Path) -> list[str]:
    plt = _plt()
    files = []
    targets = sorted({r.spec.jobs[0].target_force_n for r in records})
    for target in targets:
        recs = [r for r in records if r.spec.jobs[0].target_force_n == target]
        fig, axes = plt.subplots(len(recs), 1, figsize=(11, 3.3 * len(recs)), constrained_layout=True,
                                 squeeze=False)
        for ax, rec in zip(axes[:, 0], recs):
            row = metrics["per_target"][f"{target:g}"][rec.spec.feedback]
            if "contact_s" not in row:
                ax.set_title(f"{rec.spec.feedback}: no contact ({row['job_state']})")
                continue
            t0 = row["contact_s"]
            m = (rec.t_s >= t0 - 1.0) & (rec.t_s <= row["end_s"] + 0.5)
            t = rec.t_s[m] - t0
            ax.plot(t, rec.measured_n[m], lw=0.6, color="tab:blue", label="measured $F_n$ (F/T)")
            kind = {"acoustic": "psdregnet", "baseline": "baseline"}.get(rec.spec.feedback)
            if kind:
                ax.plot(t, rec.estimates[kind][m], lw=0.6, color="tab:orange", alpha=0.8,
                        label=f"estimate $\\hat F_n$ ({kind}, the feedback)")
            ax.plot(t, rec.fn_true_n[m], lw=0.6, color="tab:green", alpha=0.7, label="true $F_n$ (sim)")
            ax.axhline(target, color="k", ls="--", lw=0.8, label="target")
            # annotations: rise time (10 % -> 90 %), overshoot (peak), steady-state error (mean band)
            tt, ff = rec.t_s - t0, rec.measured_n
            ph = (tt >= 0) & (tt <= row["end_s"] - t0) & np.isfinite(ff)
            i10 = np.flatnonzero(ph & (ff >= 0.1 * target))
            i90 = np.flatnonzero(ph & (ff >= 0.9 * target))
            if i10.size and i90.size:
                a, b = tt[i10[0]], tt[i90[0]]
                ax.annotate("", xy=(b, 0.9 * target), xytext=(a, 0.9 * target),
                            arrowprops=dict(arrowstyle="<->", color="tab:red"))
                ax.text(b + 0.2, 0.75 * target, f"rise {row['rise_time_s']:.2f} s", color="tab:red", fontsize=8)
            ipk = np.flatnonzero(ph)
            if ipk.size:
                k = ipk[np.nanargmax(ff[ipk])]
                ax.plot(tt[k], ff[k], "v", color="tab:purple")
                ax.text(tt[k] + 0.3, ff[k], f"overshoot {row['overshoot_pct']:.1f} %", color="tab:purple", fontsize=8)
            if math.isfinite(row.get("mean_force_n", math.nan)):
                ax.axhline(row["mean_force_n"], color="tab:blue", lw=0.8, ls=":")
                ax.text(t[-1] * 0.55, target + 0.35, f"SSE {row['steady_state_error_n']:.3f} N, "
                        f"std {row['force_std_n']:.3f} N", fontsize=9)
            ax.set_ylim(0, target * 1.6)
            ax.set_ylabel("normal force (N)")
            ax.set_title(f"{target:g} N line, {rec.spec.feedback} feedback ({row['job_state']})")
            ax.legend(fontsize=7, loc="lower right")
        axes[-1, 0].set_xlabel("time since contact (s)")
        name = f"force_control_{target:g}N.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)
    # depth profiles along the edge
    fig, axes = plt.subplots(len(targets), 1, figsize=(11, 3.0 * len(targets)), constrained_layout=True, squeeze=False)
    for ax, target in zip(axes[:, 0], targets):
        for rec in (r for r in records if r.spec.jobs[0].target_force_n == target):
            row = metrics["per_target"][f"{target:g}"][rec.spec.feedback]
            ax.plot(rec.depth_x_mm, -rec.depth_mm, lw=0.9,
                    label=f"{rec.spec.feedback}: mean {row.get('depth_mean_mm', float('nan')):.3f} mm, "
                          f"residual {row.get('depth_line_residual_mm', float('nan')) * 1e3:.1f} µm")
        ax.axhline(0.0, color="tab:red", lw=0.8, label="original edge")
        ax.set_ylabel("surface (mm)")
        ax.set_title(f"{target:g} N: edge after the line (0 = original edge)")
        ax.legend(fontsize=7, loc="lower center")
    axes[-1, 0].set_xlabel("world x along the edge (mm)")
    fig.savefig(out / "depth_profiles.png", dpi=110)
    plt.close(fig)
    files.append("depth_profiles.png")
    return files


# ============================================================================ wear


def analyze_wear(records: list[RunRecord], cfg: ExperimentConfig) -> dict:
    geometry = _geometry(records[0].spec.scenario_path)
    settle = metrics_settle_s()
    methods: dict = {}
    for rec in records:
        job = rec.spec.jobs[0]
        wins = pass_windows(rec.statuses, job.job_id)
        final = rec.final_status(job.job_id)
        depths = [depth_at(rec, float(p), geometry) for p in job.points_m]
        trials = []
        for w in wins:
            a, b = w.contact_s + settle, w.end_s
            est = rec.estimates.get({"acoustic": "psdregnet", "baseline": "baseline"}.get(rec.spec.feedback, ""))
            trials.append({"true_force_mean_n": window_mean(rec.t_s, rec.fn_true_n, a, b),
                           "measured_force_mean_n": window_mean(rec.t_s, rec.measured_n, a, b),
                           "estimate_mean_n": window_mean(rec.t_s, est, a, b) if est is not None else float("nan"),
                           "mu_start": window_mean(rec.t_s, rec.mu, w.contact_s, w.contact_s + 0.5),
                           "mu_end": window_mean(rec.t_s, rec.mu, b - 0.5, b),
                           "contact_s": w.contact_s, "end_s": w.end_s})
        # a job the safety layer ended early leaves a trial cut short and the rest unground: the
        # spread is over the trials that ran their full time (all of them, or it is flagged)
        complete = [i for i, w in enumerate(wins) if w.end_s - w.contact_s >= job.duration_s - 0.05]
        full = [depths[i] for i in complete]
        methods.setdefault(wear_method(rec.spec), []).append({
            "seed": rec.spec.seed, "job_state": final.state if final else "unknown",
            "job_reason": final.reason if final else "", "depths_mm": depths, "trials_complete": len(complete),
            "spread_mm": float(max(full) - min(full)) if len(full) >= 2 else float("nan"),
            "all_trials_complete": len(complete) == len(depths), "trials": trials})
    out: dict = {"methods": methods, "points_m": [float(p) for p in records[0].spec.jobs[0].points_m]}
    for method, reps in methods.items():
        spreads = [r["spread_mm"] for r in reps]
        out[f"{method}_all_trials_complete"] = all(r["all_trials_complete"] for r in reps)
        out[f"{method}_depth_spread_mm"] = float(np.mean(spreads))
        out[f"{method}_depth_spread_std_mm"] = float(np.std(spreads))
        out[f"{method}_depths_mean_mm"] = np.mean([r["depths_mm"] for r in reps], axis=0).tolist()
    if "ft" in methods:
        out["ft_depth_spread_mm"] = out["ft_depth_spread_mm"]
    for method, key in (("acoustic", "afrg"), ("regulate_force", "regulate_force")):
        if method not in methods:
            continue
        if key != method:
            for name in ("depth_spread_mm", "depth_spread_std_mm", "depths_mean_mm", "all_trials_complete"):
                out[f"{key}_{name}"] = out.pop(f"{method}_{name}")
        drift, est_dev = [], []
        for r in methods[method]:
            tr = r["trials"]
            if len(tr) >= 2:
                drift.append(tr[-1]["true_force_mean_n"] - tr[0]["true_force_mean_n"])
                est_dev.append(max(abs(x["estimate_mean_n"] - cfg.wear.target_n) for x in tr))
        out[f"{key}_true_force_drift_n"] = float(np.mean(drift)) if drift else float("nan")
        out[f"{key}_estimate_max_deviation_n"] = float(np.mean(est_dev)) if est_dev else float("nan")
    if "afrg_true_force_drift_n" in out and "regulate_force_true_force_drift_n" in out:
        a = out["afrg_true_force_drift_n"]
        out["regulate_force_drift_ratio"] = abs(out["regulate_force_true_force_drift_n"] / a) if a else float("nan")
    for method, reps in methods.items():  # how far the disc wore: μ at the first contact, at the last retract
        firsts = [r["trials"][0]["mu_start"] for r in reps if r["trials"]]
        lasts = [r["trials"][-1]["mu_end"] for r in reps if r["trials"]]
        out[f"{'afrg' if method == 'acoustic' else method}_mu_first_last"] = [
            float(np.mean(firsts)) if firsts else float("nan"), float(np.mean(lasts)) if lasts else float("nan")]
    if "ft" in methods and "afrg_depth_spread_mm" in out:
        a = out["afrg_depth_spread_mm"]
        out["spread_ratio"] = float(out["ft_depth_spread_mm"] / a) if a > 0 else float("nan")
    return out


def plot_wear(records: list[RunRecord], metrics: dict, out: Path) -> list[str]:
    plt = _plt()
    files = []
    methods = metrics["methods"]
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    n = len(metrics["points_m"])
    width = 0.8 / max(1, len(methods))
    for k, (method, reps) in enumerate(methods.items()):
        depths = np.array([r["depths_mm"] for r in reps], dtype=float)
        x = np.arange(1, n + 1) + (k - (len(methods) - 1) / 2) * width
        label = WEAR_LABELS[method]
        spread = metrics.get("afrg_depth_spread_mm" if method == "acoustic" else f"{method}_depth_spread_mm")
        ax.bar(x, depths.mean(axis=0), width, yerr=depths.std(axis=0) if len(reps) > 1 else None, capsize=3,
               label=f"{label}: d_max - d_min {spread:.3f} mm (mean of {len(reps)})")
        for row in depths:
            ax.plot(x, row, ".", color="k", ms=3)
    ax.set_xlabel("trial (new disc, 30 s each, in order)")
    ax.set_ylabel("depth (mm)")
    ax.set_title("Depth per fixed-point trial on SUS304 under disc wear")
    ax.legend(fontsize=8, loc="lower left")
    fig.savefig(out / "wear_depths.png", dpi=110)
    plt.close(fig)
    files.append("wear_depths.png")

    fig, axes = plt.subplots(len(methods), 1, figsize=(11, 3.4 * len(methods)), constrained_layout=True,
                             squeeze=False)
    for ax, method in zip(axes[:, 0], methods):
        rec = next(r for r in records if wear_method(r.spec) == method)
        kind = {"acoustic": "psdregnet", "baseline": "baseline"}.get(rec.spec.feedback)
        ax.plot(rec.t_s, rec.measured_n, lw=0.4, color="tab:blue", alpha=0.6, label="measured (F/T)")
        ax.plot(rec.t_s, rec.fn_true_n, lw=0.8, color="tab:green", label="true $F_n$")
        if kind:
            ax.plot(rec.t_s, rec.estimates[kind], lw=0.6, color="tab:orange", label=f"estimate ({kind})")
        ax.axhline(rec.spec.jobs[0].target_force_n, color="k", ls="--", lw=0.8, label="target")
        ax.set_ylabel("normal force (N)")
        ax.set_ylim(0, 8)
        ax2 = ax.twinx()
        ax2.plot(rec.t_s, rec.mu, color="tab:gray", lw=0.8, ls=":", label="μ (disc)")
        ax2.set_ylabel("μ")
        ax2.set_ylim(0, 0.7)
        ax.set_title(f"{WEAR_LABELS[method]}, seed {rec.spec.seed}: true vs estimated force as the disc wears")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.savefig(out / "wear_forces.png", dpi=110)
    plt.close(fig)
    files.append("wear_forces.png")
    return files


# ============================================================================ running and reporting


def run_specs(specs: list[CellRunSpec], out: Path, *, in_process: bool, progress: bool, desc: str,
              start_ticks: dict[str, Sequence[int]] | None = None, log_dir: Path | None = None) -> list[RunRecord]:
    """Run every spec on the chosen backend, one after another, with one progress bar.

    ``start_ticks`` (in process only): per run name, the ticks its jobs start at (as a stack
    run recorded them in ``metrics.json`` ``runs[].start_ticks``), to reproduce that run exactly.
    """
    from tqdm import tqdm

    bar = tqdm(total=round(sum(s.sim_seconds for s in specs)), unit="sim s", desc=desc, disable=not progress,
               file=sys.stderr, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")
    acc = [0.0]

    def tick(dt: float) -> None:
        acc[0] += dt
        if acc[0] >= 1.0:
            bar.update(acc[0])
            acc[0] = 0.0

    records = []
    try:
        for spec in specs:
            bar.set_postfix_str(spec.name)
            if in_process:
                rec = run_in_process(spec, progress=tick, start_ticks=(start_ticks or {}).get(spec.name))
            else:
                rec = run_on_stack(spec, (log_dir or out / "logs") / spec.name, progress=tick)
            records.append(rec)
    finally:
        bar.close()
    return records


def _fmt(v, digits=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def report_force_estimation(m: dict, cfg: ExperimentConfig) -> list[str]:
    p = PAPER["force-estimation"]
    s = cfg.force_estimation
    lines = [
        f"F/T-controlled trials on `{s.scenario}`: per level a {s.line_s:g} s line along the edge, then "
        f"{s.points_per_level} fixed-point trials of {s.point_s:g} s; estimates paired with the F/T "
        "normal force at the same tick, from contact to the start of each retract.", "",
        "| figure | paper | ours |", "|---|---|---|",
        f"| RMSE PSDRegNet (N) | {p['rmse_n']} | {_fmt(m['rmse_n'])} |",
        f"| RMSE peak-tracking baseline (N) | worse (not quantified) | {_fmt(m['baseline_rmse_n'])} |",
        f"| pairs | {p['n_pairs']} | {m['n_pairs']} |", "",
        "| level | RMSE (N) | line | points | bias (N) | baseline RMSE (N) | pairs |", "|---|---|---|---|---|---|---|"]
    for lvl, r in m["per_level"].items():
        lines.append(f"| {lvl} N | {_fmt(r['rmse_n'])} | {_fmt(r['line_rmse_n'])} | {_fmt(r['points_rmse_n'])} | "
                     f"{_fmt(r['bias_n'])} | {_fmt(r['baseline_rmse_n'])} | {r['n_pairs']} |")
    verdict = "meets" if m["rmse_n"] <= p["rmse_n"] else "does not meet"
    lines += ["", f"PSDRegNet {verdict} the paper's 0.23 N; the baseline is "
              f"{'worse' if m['baseline_rmse_n'] > m['rmse_n'] else 'not worse'} than PSDRegNet on the same pairs.",
              "", "![estimation](estimation.png)", "", "![baseline](estimation_baseline.png)", "",
              "![traces](estimation_traces.png)"]
    return lines


def report_force_control(m: dict, cfg: ExperimentConfig) -> list[str]:
    p = PAPER["force-control"]
    lines = [f"A line along the whole edge ({m['line_length_m'] * 1e3:.0f} mm at {m['feed_rate_m_s'] * 1e3:.2f} mm/s) "
             f"on `{cfg.force_control.scenario}`, measured by the F/T sensor; steady-state window from 1 s after "
             "contact to the retract (afrg_shared.metrics.force_metrics, as the controller's job results).", "",
             "| target | feedback | SSE (N) | std (N) | SSE / std from 3 s (N) | rise (s) | overshoot (%) | "
             "depth mean (mm) | depth R² | depth residual (µm) | slope (mm/100 mm) | state |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for target, rows in m["per_target"].items():
        for fb, r in rows.items():
            lines.append(f"| {target} N | {fb} | {_fmt(r.get('steady_state_error_n'))} | {_fmt(r.get('force_std_n'))} | "
                         f"{_fmt(r.get('steady_state_error_after_3s_n'))} / {_fmt(r.get('force_std_after_3s_n'))} | "
                         f"{_fmt(r.get('rise_time_s'), 2)} | {_fmt(r.get('overshoot_pct'), 1)} | "
                         f"{_fmt(r.get('depth_mean_mm'))} | {_fmt(r.get('depth_linearity_r2'))} | "
                         f"{_fmt((r.get('depth_line_residual_mm') or math.nan) * 1e3, 1)} | "
                         f"{_fmt(r.get('depth_slope_mm_per_100mm'))} | {r['job_state']} |")
    a3 = m["per_target"].get("3", {}).get("acoustic")
    if a3:
        ok = (a3.get("steady_state_error_n", math.inf) <= p["steady_state_error_n"]
              and a3.get("force_std_n", math.inf) <= p["force_std_n"])
        lines += ["", "| at 3 N, acoustic | paper | ours |", "|---|---|---|",
                  f"| steady-state error (N) | {p['steady_state_error_n']} | {_fmt(a3.get('steady_state_error_n'))} |",
                  f"| standard deviation (N) | {p['force_std_n']} | {_fmt(a3.get('force_std_n'))} |", "",
                  f"AFRG at 3 N {'meets' if ok else 'does not meet'} the paper's figures."]
    lines += [""] + [f"![{t} N](force_control_{t}N.png)" for t in m["per_target"]] + ["", "![depth](depth_profiles.png)"]
    lines += ["", "R² of a nearly flat profile is dominated by noise (afrg_shared.metrics.linearity_r2); the "
              "residual around the best line and its slope say more."]
    return lines


def report_wear(m: dict, cfg: ExperimentConfig) -> list[str]:
    p = PAPER["wear"]
    s = cfg.wear
    lines = [f"`{s.scenario}`, {s.target_n:g} N, a new disc per repetition, {s.trials} fixed-point trials of "
             f"{s.trial_s:g} s, {s.repetitions} repetitions per method (seed, seed+1, ...; the same seeds for both).",
             "", "| figure | paper | ours |", "|---|---|---|",
             f"| d_max - d_min, F/T (mm) | {p['ft_depth_spread_mm']} | {_fmt(m.get('ft_depth_spread_mm'))} |",
             f"| d_max - d_min, AFRG (mm) | {p['afrg_depth_spread_mm']} | {_fmt(m.get('afrg_depth_spread_mm'))} |",
             f"| ratio F/T / AFRG | ~{p['spread_ratio']:g} | {_fmt(m.get('spread_ratio'), 1)} |",
             f"| true F_n drift under AFRG, trial 1 -> {s.trials} (N) | rises (not quantified) | "
             f"{_fmt(m.get('afrg_true_force_drift_n'))} |",
             f"| AFRG estimate, max deviation of a trial's mean from target (N) | stays at target | "
             f"{_fmt(m.get('afrg_estimate_max_deviation_n'))} |",
             f"| d_max - d_min, AFRG regulate = force (mm) | - | {_fmt(m.get('regulate_force_depth_spread_mm'))} |",
             f"| true F_n drift, AFRG regulate = force (N) | - | {_fmt(m.get('regulate_force_true_force_drift_n'))} "
             f"({_fmt(m.get('regulate_force_drift_ratio'), 2)} of regulate = removal's; target <= 0.30) |", "",
             "| method | rep | seed | depths per trial (mm) | spread (mm) | true F_n per trial (N) | μ end of trial | state |",
             "|---|---|---|---|---|---|---|---|"]
    for method, reps in m["methods"].items():
        for i, r in enumerate(reps):
            lines.append(f"| {method} | {i} | {r['seed']} | {', '.join(_fmt(d) for d in r['depths_mm'])} | "
                         f"{_fmt(r['spread_mm'])} | {', '.join(_fmt(t['true_force_mean_n'], 2) for t in r['trials'])} | "
                         f"{', '.join(_fmt(t['mu_end'], 2) for t in r['trials'])} | {r['job_state']} |")
    ratio = m.get("spread_ratio", math.nan)
    mu = m.get("ft_mu_first_last", [math.nan, math.nan])
    for method in m["methods"]:
        key = "afrg" if method == "acoustic" else method
        if not m.get(f"{key}_all_trials_complete", True):
            why = sorted({r["job_reason"] for r in m["methods"][method] if not r["all_trials_complete"]})
            lines += ["", f"**{method} feedback: not every trial ran its full time** (the controller's safety layer "
                      f"ended the job: {'; '.join(why)}); spreads are over the completed trials only."]
    lines += ["", f"Spread ratio {_fmt(ratio, 1)} ({'meets' if ratio >= 4 else 'does not meet'} SPEC's >= 4x "
              f"and the paper's ~4x). Under F/T feedback μ fell from {_fmt(mu[0], 2)} at the first contact to "
              f"{_fmt(mu[1], 2)} at the last retract (mean over repetitions). The F/T spread is bounded by how far "
              "the simulated disc wears (docs/robot_sim.md, 'Calibration': five 30 s trials take μ from 0.55 to "
              "~0.34, ~0.13 mm spread under an ideal force servo, where the paper measured 0.38 mm; more wear "
              "would push the true force under AFRG past the 7 N hard limit).",
              "", "![depths](wear_depths.png)", "", "![forces](wear_forces.png)"]
    return lines


REPORTS = {"force-estimation": report_force_estimation, "force-control": report_force_control, "wear": report_wear}


def run_experiment(name: str, out: Path, cfg: ExperimentConfig, *, seed: int, model: str, in_process: bool,
                   progress: bool = True, command: str = "",
                   start_ticks: dict[str, Sequence[int]] | None = None, log_dir: Path | None = None) -> dict:
    """Run one experiment into ``out``; returns its metrics (also in ``out/metrics.json``).

    ``start_ticks``: see :func:`run_specs` (replaying a stack run in process). ``log_dir``: the
    services' logs, one directory per cell run (default ``out/logs``).
    """
    out.mkdir(parents=True, exist_ok=True)
    specs = PLANS[name](cfg, seed, model)
    wall0 = time.perf_counter()
    records = run_specs(specs, out, in_process=in_process, progress=progress, desc=name, start_ticks=start_ticks,
                        log_dir=log_dir)
    wall = time.perf_counter() - wall0
    if name == "force-estimation":
        metrics, cat = analyze_force_estimation(records, cfg)
        figures = plot_estimation(cat, metrics, out) + [plot_estimation_traces(records, out)]
    elif name == "force-control":
        metrics = analyze_force_control(records, cfg)
        figures = plot_force_control(records, metrics, out)
    else:
        metrics = analyze_wear(records, cfg)
        figures = plot_wear(records, metrics, out)
    section_name = name.replace("-", "_")
    metrics.update({
        "experiment": name, "backend": "in-process" if in_process else "stack (services over Zenoh, lock-step)",
        "seed": seed, "model": _shown_path(model), "model_sha256": _sha256(model), "command": command, "wall_s": wall,
        "sim_s": float(sum(r.t_s[-1] - r.t_s[0] for r in records if r.t_s.size)),
        "runs": [{"name": r.spec.name, "seed": r.spec.seed, "feedback": r.spec.feedback, "wall_s": r.wall_s,
                  "start_ticks": r.start_ticks, **r.extra} for r in records],
        "settings": {**to_dict(getattr(cfg, section_name)), **to_dict(cfg.experiment)},
        "paper": PAPER[name], "figures": figures})
    (out / "metrics.json").write_text(json.dumps(_finite(metrics), indent=2))
    head = [f"# Experiment: {name}", "",
            f"Command: `{command}`  ",
            f"Seed: {seed}; backend: {metrics['backend']}; model: `{metrics['model']}` (sha256 {metrics['model_sha256'][:16]})  ",
            f"Wall time {wall:.0f} s for {metrics['sim_s']:.0f} s simulated ({platform.node()}, "
            f"{platform.processor() or platform.machine()}).", ""]
    (out / "report.md").write_text("\n".join(head + REPORTS[name](metrics, cfg)) + "\n")
    return metrics


def _sha256(path: str) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def default_model() -> str | None:
    from afrg_estimator.modelfile import default_model_path

    p = default_model_path()
    return str(p) if p is not None else None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="afrg experiment", description=__doc__.splitlines()[0])
    p.add_argument("name", choices=(*EXPERIMENTS, "all"))
    p.add_argument("--out", type=Path, required=True, help="output directory (`all`: one subdirectory each)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed of the first run (others: seed + index)")
    p.add_argument("--model", help="PSDRegNet model file (default: the shipped one)")
    p.add_argument("--in-process", action="store_true", help="compose the cores in this process (faster)")
    p.add_argument("--config", type=Path, help="TOML with [experiment], [force_estimation], [force_control], [wear]")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a setting, e.g. wear.trial_s=5")
    p.add_argument("--replay", type=Path, metavar="METRICS_JSON",
                   help="with --in-process: start each job at the tick a stack run recorded (its metrics.json)")
    p.add_argument("--log-dir", type=Path, help="the services' logs (default: a new temporary directory)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        cfg = load_config(ExperimentConfig, file=a.config, overrides=a.set, env={})
        model = a.model or default_model()
        if model is None:
            raise ConfigError("no model: the shipped model is not installed; give --model FILE")
        if not Path(model).is_file():
            raise ConfigError(f"--model {model}: no such file")
        model = str(Path(model).resolve())
        replay = None
        if a.replay is not None:
            if not a.in_process:
                raise ConfigError("--replay needs --in-process (it replays a stack run in this process)")
            try:
                replay = {r["name"]: r["start_ticks"] for r in json.loads(a.replay.read_text())["runs"]}
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ConfigError(f"--replay {a.replay}: not an experiment's metrics.json ({exc})") from None
    except ConfigError as exc:
        print(f"afrg experiment: {exc}", file=sys.stderr)
        return 2
    from .up import stop_children_on_sigterm

    stop_children_on_sigterm()  # a killed experiment still stops its stack's processes by PID
    command = "afrg experiment " + " ".join(argv)
    names = EXPERIMENTS if a.name == "all" else (a.name,)
    # logs stay out of the results directory (which is meant to be committed)
    log_root = a.log_dir or Path(tempfile.mkdtemp(prefix="afrg-experiment-logs-"))
    summary = {}
    for name in names:
        out = a.out / name if a.name == "all" else a.out
        try:
            m = run_experiment(name, out, cfg, seed=a.seed, model=model, in_process=a.in_process,
                               progress=not a.no_progress, command=command, start_ticks=replay,
                               log_dir=log_root / name)
        except (RuntimeError, ConfigError) as exc:
            print(f"afrg experiment {name}: {exc}\n(service logs in {log_root / name})", file=sys.stderr)
            return 1
        summary[name] = m
        print(f"afrg experiment {name}: wrote {out}/metrics.json, report.md and {len(m['figures'])} figures "
              f"in {m['wall_s']:.0f} s")
    if a.name == "all":
        walls = ", ".join(f"{n} {summary[n]['wall_s']:.0f} s" for n in EXPERIMENTS)
        text = ["# Results: the paper beside this project", "",
                f"`{command}` (seed {a.seed}, model `{_shown_path(model)}`, sha256 {_sha256(model)[:16]}); "
                f"wall time: {walls}.", "",
                *results_table(summary), "", "Details, figures and the reasons for each shortfall: "
                + ", ".join(f"[{n}]({n}/report.md)" for n in EXPERIMENTS) + "."]
        (a.out / "README.md").write_text("\n".join(text) + "\n")
        print(f"afrg experiment: wrote {a.out / 'README.md'}")
    return 0


def results_table(summary: dict[str, dict]) -> list[str]:
    """Markdown: the paper's headline figures beside ours, with the command of each."""
    rows = ["| experiment | figure | paper | this project | command |", "|---|---|---|---|---|"]
    fe, fc, we = (summary.get(n) for n in EXPERIMENTS)
    if fe:
        cmd = f"`{fe['command']}`"
        rows += [f"| force estimation | RMSE PSDRegNet (N) | 0.23 | {_fmt(fe['rmse_n'])} | {cmd} |",
                 f"| force estimation | RMSE baseline (N) | worse | {_fmt(fe['baseline_rmse_n'])} | |",
                 f"| force estimation | pairs | 13813 | {fe['n_pairs']} | |"]
    if fc:
        cmd = f"`{fc['command']}`"
        for target, rows_t in fc["per_target"].items():
            for fb, r in rows_t.items():
                paper = "0.05 / 0.07" if (target == "3" and fb == "acoustic") else "—"
                rows.append(f"| force control {target} N, {fb} | SSE / std (N) | {paper} | "
                            f"{_fmt(r.get('steady_state_error_n'))} / {_fmt(r.get('force_std_n'))} | {cmd} |")
                cmd = ""
    if we:
        cmd = f"`{we['command']}`"
        rows += [f"| wear | d_max - d_min F/T (mm) | 0.38 | {_fmt(we.get('ft_depth_spread_mm'))} | {cmd} |",
                 f"| wear | d_max - d_min AFRG (mm) | 0.09 | {_fmt(we.get('afrg_depth_spread_mm'))} | |",
                 f"| wear | ratio | ~4 | {_fmt(we.get('spread_ratio'), 1)} | |",
                 f"| wear | true F_n drift under AFRG (N) | rises | {_fmt(we.get('afrg_true_force_drift_n'))} | |",
                 f"| wear | true F_n drift, AFRG regulate = force (N) | - | "
                 f"{_fmt(we.get('regulate_force_true_force_drift_n'))} | |"]
    return rows


def _run(argv: list[str]) -> int:
    return main(argv)


COMMAND = Command("run the paper's experiments (force-estimation, force-control, wear, all): metrics, figures, report",
                  _run)
