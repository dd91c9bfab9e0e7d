"""``afrg bench estimator``: per-frame latency of the estimators, and training throughput.

- PSDRegNet per frame (stack update + forward pass), one intra-op thread: target p99 <= 0.3 ms.
- The baseline per frame, for comparison.
- PSD encode + PSDRegNet per frame (SPEC target p99 <= 0.5 ms), when ``afrg_audio.encoder`` exists.
- With ``--train-stacks N``: the paper's training on N synthetic stacks, extrapolated to 5 epochs
  of 140,000 stacks (1400 s at 100 Hz); target <= 2 min on 2 cores.
- With ``--cells N[,N..]`` instead: one estimator for many cells (batched throughput beside the
  GEMM rate, real-time latency over Zenoh; :mod:`afrg_estimator.bench_cells`).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _time_steps(estimator, frames: np.ndarray, warm: int) -> list[float]:
    for f in frames[:warm]:
        estimator.step(f)
    out = []
    for f in frames[warm:]:
        t0 = time.perf_counter()
        estimator.step(f)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _bundle(model: str | None):
    from .model import PSDRegNet
    from .modelfile import load_model, save_model

    if model:
        return load_model(model)
    with tempfile.TemporaryDirectory() as tmp:
        path = save_model(Path(tmp) / "random.pt", PSDRegNet(), label_mean_n=3.0, label_std_n=1.5,
                          encoder_settings={"sample_rate_hz": 96000, "window_s": 0.1, "control_rate_hz": 100.0,
                                            "f_start_hz": 250.0, "n_bins": 35})
        return load_model(path)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg bench estimator", description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model file (default: a randomly initialised PSDRegNet)")
    parser.add_argument("--frames", type=int, default=3000, help="timed frames per estimator")
    parser.add_argument("--train-stacks", type=int, default=0,
                        help="also time training on this many synthetic stacks (0 = skip)")
    parser.add_argument("--train-threads", type=int, default=2)
    parser.add_argument("--cells", metavar="N[,N..]",
                        help="instead: one estimator for N cells each (batched throughput, real-time latency)")
    parser.add_argument("--seconds", type=float, default=5.0, help="with --cells: real-time seconds per N")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="with --cells: each cell's frame rate")
    parser.add_argument("--threads", type=int, default=1, help="with --cells: intra-op threads (GEMM rate too)")
    parser.add_argument("--realtime-priority", type=int, default=10, metavar="P",
                        help="with --cells: the estimator runs under SCHED_FIFO at P, as afrg up --realtime runs "
                             "a cell (0: the normal scheduler)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.cells:
        return _bench_cells(args)

    import torch

    from afrg_shared.bench import format_table, percentiles, report

    from .baseline import PeakTrackerParams, PeakTrackingEstimator, FrequencyForceCurve
    from .core import PsdRegNetEstimator, set_intra_op_threads
    from .synthetic import synth_frames

    set_intra_op_threads(1)
    rng = np.random.default_rng(0)
    bundle = _bundle(args.model)
    force = 3.0 + np.sin(np.linspace(0, 20, args.frames + 100))
    frames = synth_frames(force, rng, n_bins=bundle.n_bins)
    rows, figures = [], {}

    net_est = PsdRegNetEstimator(bundle)
    ms = percentiles(_time_steps(net_est, frames, warm=100))
    rows.append(["psdregnet per frame", ms["p50"], ms["p99"], ms["n"], "<= 0.3"])
    figures["psdregnet_ms"] = ms

    base = PeakTrackingEstimator(PeakTrackerParams(250.0, 10.0),
                                 FrequencyForceCurve(np.array([300.0, 550.0]), np.array([7.0, 0.0])))
    ms = percentiles(_time_steps(base, frames, warm=100))
    rows.append(["baseline per frame", ms["p50"], ms["p99"], ms["n"], ""])
    figures["baseline_ms"] = ms

    try:
        from afrg_audio.encoder import EncoderSettings, PsdEncoder
    except ImportError:
        figures["encode_plus_psdregnet_ms"] = None
        rows.append(["encode + psdregnet", "n/a", "n/a", 0, "<= 0.5 (afrg_audio.encoder missing)"])
    else:
        settings = EncoderSettings(**bundle.encoder_settings)
        enc = PsdEncoder(settings)
        hop = int(round(settings.sample_rate_hz / settings.control_rate_hz))
        audio = (0.1 * rng.standard_normal(hop * (args.frames + 200))).astype(np.float32)
        net_est.reset()
        times = []
        for i in range(args.frames + 200):
            t0 = time.perf_counter()
            for f in enc.feed(audio[i * hop : (i + 1) * hop]):
                net_est.step(f)
            if i >= 200:
                times.append((time.perf_counter() - t0) * 1e3)
        ms = percentiles(times)
        rows.append(["encode + psdregnet", ms["p50"], ms["p99"], ms["n"], "<= 0.5"])
        figures["encode_plus_psdregnet_ms"] = ms

    if args.train_stacks:
        from .stacks import build_stacks
        from .synthetic import synth_trials
        from .train import TrainSettings, train_psdregnet

        per_trial = 1000
        n_trials = max(2, int(np.ceil((args.train_stacks / 0.8) / (per_trial - 39))))
        stacks = build_stacks(synth_trials(n_trials, per_trial, seed=1))
        stacks = stacks.subset(np.arange(min(len(stacks), int(args.train_stacks / 0.8))))
        result = train_psdregnet(stacks, TrainSettings(epochs=1, intra_op_threads=args.train_threads),
                                 progress=False)
        per_stack_s = result.history[0].seconds / len(stacks)
        full_s = per_stack_s * 140_000 * 5
        figures["train"] = {"stacks": len(stacks), "epoch_seconds": result.history[0].seconds,
                            "threads": args.train_threads, "seconds_per_stack_epoch": per_stack_s,
                            "extrapolated_5_epochs_140k_stacks_s": full_s}
        rows.append([f"train 1 epoch, {len(stacks)} stacks", result.history[0].seconds, "", 1, ""])
        rows.append(["-> 5 epochs x 140k stacks (s)", full_s, "", "", "<= 120"])
        set_intra_op_threads(1)

    table = format_table(["what", "p50 ms", "p99 ms", "n", "target"], rows)
    table += f"\n\ntorch {torch.__version__}, intra-op threads for inference: 1"
    report("estimator", figures, table, args.json)
    return 0


def _bench_cells(args) -> int:
    from afrg_shared.bench import format_table, report

    from .bench_cells import COLUMNS, run

    try:
        counts = [int(n) for n in args.cells.split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        print(f"afrg bench estimator: --cells {args.cells!r} must be positive integers, e.g. 1,8", file=sys.stderr)
        return 2
    if not 0 <= args.realtime_priority <= 99:
        print(f"afrg bench estimator: --realtime-priority {args.realtime_priority} must be within 0-99", file=sys.stderr)
        return 2
    figures, rows = run(_bundle(args.model), args.model, counts, args.seconds, args.rate_hz, max(1, args.threads),
                        args.realtime_priority)
    table = format_table(COLUMNS, rows)
    table += (f"\n\nPSDRegNet {figures['flop_per_frame'] / 1e6:.2f} MFLOP per frame; GEMM on {figures['threads']} "
              f"thread(s) (fastest torch.mm, 256^2-1024^2 fp32) {figures['gemm_peak_gflop_s']:.1f} GFLOP/s in this run; "
              "real time "
              f"{args.seconds:g} s per N at {args.rate_hz:g} Hz over Zenoh (late: estimate after one period), "
              + (f"SCHED_FIFO {args.realtime_priority}" if args.realtime_priority else "normal scheduler"))
    report("estimator", figures, table, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
