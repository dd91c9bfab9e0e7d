"""``afrg bench transport``: one Zenoh hop of our messages vs a raw zenoh-python ping-pong.

Two processes on loopback. For every message type (at its real size) the parent encodes and
publishes, the echo process decodes, validates, re-encodes and publishes back, and the parent
decodes: half the round trip is one hop of codec + session. In the same run, interleaved sample
by sample, the same payload size goes through a raw bytes ping-pong. Target: ratio <= 1.2 at p50.

Each callback here runs on cold caches (the process slept since the last message), where Python
work costs several times what a warm ``timeit`` loop shows; that is the cost a service pays too.
``AFRG_PURE_PYTHON_CODEC=1 afrg bench transport`` measures the generated-Python codec instead
of the compiled one (both processes inherit the setting).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time

import zenoh

from .bench import format_table, percentiles, report
from .config import ZenohSettings
from .examples import example_messages
from .messages import compiled_codec_enabled, message_types
from .procs import ManagedProcess, free_port, wait_for
from .session import open_session

PREFIX = "afrg-bench/transport"


def echo(listen: str) -> int:
    """The far end: echo raw payloads as they are, and our messages through the codec."""
    types = message_types()
    session = open_session(ZenohSettings(listen=[listen]))
    pubs: dict[str, zenoh.Publisher] = {}

    def publisher(key: str) -> zenoh.Publisher:
        if key not in pubs:
            pubs[key] = session.declare_publisher(key, express=True)
        return pubs[key]

    def on_ping(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        mode, kind = key.split("/")[-2:]
        pong_key = f"{PREFIX}/pong/{mode}/{kind}"
        if mode == "raw":
            publisher(pong_key).put(sample.payload)
        else:
            msg = types[kind].decode(sample.payload.to_bytes())
            publisher(pong_key).put(msg.encode())

    sub = session.declare_subscriber(f"{PREFIX}/ping/**", on_ping)
    ready = session.declare_queryable(f"{PREFIX}/ready", lambda q: q.reply(f"{PREFIX}/ready", b"ok"))
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        ready.undeclare()
        session.close()
    return 0


def measure(samples: int, warmup: int) -> list[dict]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    child = ManagedProcess("bench-echo", [sys.executable, "-m", "afrg_shared.bench_transport", "--echo", endpoint])
    session = None
    try:
        session = open_session(ZenohSettings(connect=[endpoint]))

        def echo_ready() -> bool:
            return any(r.ok is not None for r in session.get(f"{PREFIX}/ready", timeout=0.5))

        if not wait_for(echo_ready, timeout_s=20.0, interval_s=0.2):
            raise RuntimeError("echo process did not come up")
        types = message_types()
        arrivals: queue.SimpleQueue = queue.SimpleQueue()

        def on_pong(sample: zenoh.Sample) -> None:
            mode, kind = str(sample.key_expr).split("/")[-2:]
            payload = sample.payload.to_bytes()
            if mode == "ours":
                types[kind].decode(payload)
            arrivals.put(time.perf_counter())

        sub = session.declare_subscriber(f"{PREFIX}/pong/**", on_pong)
        rows = []
        for msg in example_messages():
            size = len(msg.encode())
            filler = bytes(size)
            pub_ours = session.declare_publisher(f"{PREFIX}/ping/ours/{msg.KIND}", express=True)
            pub_raw = session.declare_publisher(f"{PREFIX}/ping/raw/{msg.KIND}", express=True)
            rtts = {"ours": [], "raw": []}
            for i in range(warmup + samples):
                for mode in ("ours", "raw"):
                    start = time.perf_counter()
                    if mode == "ours":
                        pub_ours.put(msg.encode())
                    else:
                        pub_raw.put(filler)
                    end = arrivals.get(timeout=5.0)
                    if i >= warmup:
                        rtts[mode].append((end - start) / 2 * 1e6)
            pub_ours.undeclare()
            pub_raw.undeclare()
            ours, raw = percentiles(rtts["ours"]), percentiles(rtts["raw"])
            rows.append({"message": msg.KIND, "payload_bytes": size, "ours_p50_us": ours["p50"],
                         "ours_p99_us": ours["p99"], "raw_p50_us": raw["p50"], "raw_p99_us": raw["p99"],
                         "ratio_p50": ours["p50"] / raw["p50"], "ratio_p99": ours["p99"] / raw["p99"],
                         "samples": ours["n"]})
        sub.undeclare()
        return rows
    finally:
        if session is not None:
            session.close()
        child.stop()


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg bench transport", description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000, help="round trips per message type and mode")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return echo(args.echo)
    load_before = os.getloadavg()
    rows = measure(args.samples, args.warmup)
    load_after = os.getloadavg()
    table = format_table(
        ["message", "bytes", "ours p50 µs", "ours p99 µs", "raw p50 µs", "raw p99 µs", "ratio p50", "ratio p99"],
        [[r["message"], r["payload_bytes"], r["ours_p50_us"], r["ours_p99_us"], r["raw_p50_us"],
          r["raw_p99_us"], r["ratio_p50"], r["ratio_p99"]] for r in rows])
    worst = max(r["ratio_p50"] for r in rows)
    codec = "compiled" if compiled_codec_enabled() else "generated Python"
    table += (f"\n\nworst ratio p50: {worst:.3f} (target <= 1.2); {rows[0]['samples']} round trips per type and mode"
              f"\ncodec: {codec}"
              f"\nload average (1/5/15 min): {_load(load_before)} before, {_load(load_after)} after"
              " (other processes on the machine inflate both columns, not evenly)")
    report("transport", {"one_way_latency_us": rows, "worst_ratio_p50": worst, "target_ratio_p50": 1.2, "codec": codec,
                         "load_average_before": list(load_before), "load_average_after": list(load_after)},
           table, args.json)
    return 0


def _load(avg: tuple[float, float, float]) -> str:
    return "/".join(f"{x:.2f}" for x in avg)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
