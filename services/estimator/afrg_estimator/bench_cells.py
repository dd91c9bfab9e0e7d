"""``afrg bench estimator --cells N[,N..]``: one estimator for many cells.

Per number of cells N:

- **Throughput** of the batching core (:class:`~afrg_estimator.batching.CellEstimators`, one
  thread, in-process): batches of one frame of each of N cells with full stacks, back to back
  (``frames_per_s``, with the confidence checks, stacks and messages, averaged over the run);
  and of the network alone on the same batch (its fastest pass). Each as achieved GFLOP/s
  beside the single-core GEMM rate (``torch.mm`` of two square fp32 matrices of 256, 512 and
  1024, its fastest product, measured before each N; the highest of the run is the denominator): the network's
  is ``gemm_fraction``, the whole core's ``core_gemm_fraction``. Fastest passes against fastest
  products, so other load on the machine costs both alike.
- **Real time over Zenoh**: ``afrg estimator --cells`` in its own process, N cells' PSD frames
  published from this process at the control rate (phases spread over the period), each
  estimate's latency from publishing its frame to receiving the estimate (one clock, this
  process), p50/p99, the share of frames whose estimate came later than one control period
  ("late"), and the smallest share of its frames any cell got answered ("starved" if < 1).

Issue #19's targets: >= 80 % of the GEMM rate at batch >= 8; 8 cells at 100 Hz with p99 <= 10 ms
and < 0.1 % late.
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch


def network_flop(n_bins: int = 35, stack_len: int = 40) -> int:
    """Floating-point operations (2 per multiply-add) of one PSDRegNet pass, from the layer shapes."""
    from .model import PSDRegNet

    net = PSDRegNet(n_bins, stack_len)
    flop = 0
    x = torch.zeros(1, 1, n_bins, stack_len)
    with torch.no_grad():
        for layer in list(net.features) + list(net.head):
            y = layer(x)
            if isinstance(layer, torch.nn.Conv2d):
                flop += 2 * y.numel() * layer.in_channels * layer.kernel_size[0] * layer.kernel_size[1]
            elif isinstance(layer, torch.nn.Linear):
                flop += 2 * layer.in_features * layer.out_features
            x = y
    return flop


def gemm_peak_gflop_s(sizes: tuple[int, ...] = (256, 512, 1024), seconds: float = 1.0) -> float:
    """The best fp32 GEMM rate of ``torch.mm`` on this thread count, in GFLOP/s: its fastest
    square product of each size over ``seconds`` in all (short products find the core alone on a
    shared machine as often as a network pass does)."""
    best = 0.0
    for n in sizes:
        a, b = torch.rand(n, n), torch.rand(n, n)
        torch.mm(a, b)
        end = time.perf_counter() + seconds / len(sizes)
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = max(best, 2 * n**3 / (time.perf_counter() - t0) / 1e9)
    return best


def _frames(n: int, n_bins: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    psd = 0.02 * rng.random((n, n_bins))
    psd[np.arange(n), rng.integers(6, n_bins - 6, n)] = 1.0
    return psd.astype(np.float32)


def core_throughput(bundle, cells: int, seconds: float) -> dict:
    """Back-to-back batches of one full-stack frame per cell through :class:`CellEstimators`."""
    from afrg_shared.messages import PsdFrame

    from .batching import CellEstimators

    est = CellEstimators.from_bundle("psdregnet", bundle, 0.5, warmup_runs=20)
    psd = _frames(512, bundle.n_bins, 1)
    names = [f"c{i}" for i in range(cells)]

    def batch(tick: int) -> list:
        return [(c, PsdFrame(seq=tick, t=tick / 100, tick=tick, f_start_hz=est.band.f_start_hz,
                             df_hz=est.band.df_hz, psd=psd[(tick + k) % len(psd)])) for k, c in enumerate(names)]

    tick = 0
    for tick in range(bundle.stack_len + 5):  # fill every stack, warm the batch size up
        est.estimate(batch(tick))
    batches = [batch(t) for t in range(tick + 1, tick + 513)]  # messages built outside the clock
    before = est.batched_frames
    done, t0 = 0, time.perf_counter()
    for b in batches:
        est.estimate(b)
        done += 1
        if time.perf_counter() - t0 >= seconds:
            break
    dt = time.perf_counter() - t0
    if est.batched_frames - before != done * cells:
        raise RuntimeError("a timed frame did not go through the network")
    x = torch.from_numpy(np.stack([st.estimator.stack for st in est.cells.values()])).unsqueeze(1)
    forward = next(iter(est.cells.values())).estimator.forward_module
    best, passes, t1 = math.inf, 0, time.perf_counter()
    with torch.inference_mode():
        while time.perf_counter() - t1 < seconds / 2 or passes < 3:
            t2 = time.perf_counter()
            forward(x)
            best = min(best, time.perf_counter() - t2)
            passes += 1
    return {"cells": cells, "batches": done, "frames_per_s": done * cells / dt, "ms_per_batch": dt / done * 1e3,
            "network_frames_per_s": cells / best}


def realtime(model_path: str, cells: int, seconds: float, rate_hz: float, n_bins: int, threads: int = 1,
             priority: int = 0) -> dict:
    """N cells' frames at ``rate_hz`` through an ``afrg estimator --cells`` process; with
    ``priority`` > 0 the estimator runs under SCHED_FIFO at it, as ``afrg up --realtime`` runs a
    cell's loop (docs/architecture.md, "Real time on a shared machine"). This process, the cells,
    keeps the normal scheduler: it may be a test's, whose later children must not inherit it."""
    from afrg_shared.config import ZenohSettings
    from afrg_shared.keys import CellKeys, cell_of, cell_pattern, cells_key
    from afrg_shared.messages import ForceEstimate, PsdFrame
    from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for
    from afrg_shared.runtime import query_stats
    from afrg_shared.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    home = CellKeys("benchhome")
    names = [f"bench{i}" for i in range(cells)]
    with tempfile.TemporaryDirectory() as logs:
        proc = ManagedProcess("estimator", afrg_argv(
            "estimator", "--model", model_path, "--cells", "bench*", "--cell", home.cell, "--listen", endpoint,
            "--set", 'time.mode="realtime"', "--set", f"time.control_rate_hz={rate_hz}",
            "--set", f"estimator.intra_op_threads={threads}", "--set", f"time.realtime_priority={priority}"),
            log_dir=logs)
        session = open_session(ZenohSettings(connect=[endpoint]))
        try:
            if not wait_for(lambda: query_stats(session, home, "estimator", 0.5) is not None or not proc.alive(),
                            60.0, 0.2) or not proc.alive():
                raise RuntimeError(f"afrg estimator did not start:\n{proc.output()[-2000:]}")
            sent: dict[tuple[str, int], float] = {}
            latency: dict[str, list[float]] = {c: [] for c in names}
            lock = threading.Lock()

            def on_estimate(sample) -> None:
                now = time.perf_counter()
                est = ForceEstimate.decode(sample.payload.to_bytes())
                cell = cell_of(str(sample.key_expr))
                with lock:
                    t0 = sent.pop((cell, est.tick), None)
                    if t0 is not None:
                        latency[cell].append(now - t0)

            sub = session.declare_subscriber(cells_key(cell_pattern("bench*"), home.force_estimate), on_estimate)
            pubs = [session.declare_publisher(CellKeys(c).audio_psd) for c in names]
            psd = _frames(1024, n_bins, 2)
            period = 1.0 / rate_hz
            ticks = int(seconds * rate_hz)
            warm = min(ticks // 2, int(rate_hz))  # the first second fills the stacks: not counted
            start = time.perf_counter() + 0.1
            for tick in range(ticks):
                for k, (cell, pub) in enumerate(zip(names, pubs)):
                    due = start + (tick + k / cells) * period  # phases spread over the period
                    pause = due - time.perf_counter()
                    if pause > 0:
                        time.sleep(pause)
                    frame = PsdFrame(seq=tick, t=tick * period, tick=tick, f_start_hz=250.0, df_hz=10.0,
                                     psd=psd[(tick * cells + k) % len(psd)]).encode()
                    with lock:
                        if tick >= warm:
                            sent[(cell, tick)] = time.perf_counter()
                    pub.put(frame)
            wait_for(lambda: not sent, 2.0, 0.05)
            stats = query_stats(session, home, "estimator", 2.0) or {}
            sub.undeclare()
        finally:
            session.close()
            proc.stop()
    counted = ticks - warm
    lat = np.concatenate([np.asarray(v) for v in latency.values()]) * 1e3
    shares = [len(v) / counted for v in latency.values()]
    return {"cells": cells, "rate_hz": rate_hz, "seconds": seconds, "frames": counted * cells,
            "answered": int(lat.size), "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "late_fraction": float((lat > period * 1e3).sum() + (counted * cells - lat.size)) / (counted * cells),
            "min_cell_share": float(min(shares)), "batching": stats.get("batching")}


def run(bundle, model_path: str | None, cell_counts: list[int], seconds: float, rate_hz: float,
        threads: int = 1, priority: int = 0) -> tuple[dict, list]:
    """Every figure for each N in ``cell_counts`` on ``threads`` intra-op threads (the GEMM rate
    too), the real-time part at SCHED_FIFO ``priority`` (0: the normal scheduler); ``(figures,
    table rows)``."""
    from .core import set_intra_op_threads
    from .modelfile import save_model

    set_intra_op_threads(threads)
    flop = network_flop(bundle.n_bins, bundle.stack_len)
    peak = gemm_peak_gflop_s()
    cores, per, rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        if model_path is None:
            model_path = str(save_model(Path(tmp) / "bench.pt", bundle.net, label_mean_n=bundle.label_mean_n,
                                        label_std_n=bundle.label_std_n, encoder_settings=bundle.encoder_settings))
        for n in cell_counts:
            peak = max(peak, gemm_peak_gflop_s(seconds=0.5))
            cores.append(core_throughput(bundle, n, min(seconds, 2.0)))
        for n, core in zip(cell_counts, cores):
            gflop, net_gflop = core["frames_per_s"] * flop / 1e9, core["network_frames_per_s"] * flop / 1e9
            rt = realtime(model_path, n, seconds, rate_hz, bundle.n_bins, threads, priority)
            per.append({**core, "gflop_s": gflop, "core_gemm_fraction": gflop / peak, "network_gflop_s": net_gflop,
                        "gemm_fraction": net_gflop / peak, "realtime": rt})
            rows.append([n, core["frames_per_s"], gflop / peak, net_gflop, net_gflop / peak,
                         rt["latency_p50_ms"], rt["latency_p99_ms"],
                         100 * rt["late_fraction"], rt["min_cell_share"],
                         (rt["batching"] or {}).get("mean_batch", float("nan"))])
    last = per[-1]
    figures = {"flop_per_frame": flop, "gemm_peak_gflop_s": peak, "threads": threads, "rate_hz": rate_hz,
               "realtime_priority": priority,
               "per_cells": per,
               "cells": last["cells"], "frames_per_s": last["frames_per_s"], "gemm_fraction": last["gemm_fraction"],
               "latency_p99_ms": last["realtime"]["latency_p99_ms"]}
    return figures, rows


COLUMNS = ["cells", "core frames/s", "core of GEMM", "net GFLOP/s", "net of GEMM", "rt p50 ms", "rt p99 ms", "late %", "min cell share",
           "mean batch"]
