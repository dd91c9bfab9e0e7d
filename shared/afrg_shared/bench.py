"""``afrg bench NAME``: benchmarks that print a table and, with ``--json``, one JSON object.

Benchmarks are contributed by packages under the ``afrg.bench`` entry-point group; each entry
is ``main(argv) -> int`` and reports through :func:`report`.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from importlib.metadata import entry_points
from typing import Iterable, Sequence

import numpy as np

from .cli import Command


def machine_info() -> dict:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem_gib = None
    try:
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": mem_gib, "os": platform.platform(),
            "python": platform.python_version()}


def percentiles(samples: Iterable[float]) -> dict:
    arr = np.asarray(list(samples), dtype=float)
    if arr.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "mean": float("nan")}
    return {"n": int(arr.size), "p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)),
            "mean": float(arr.mean())}


def format_table(columns: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def cell(v: object) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    text = [[cell(v) for v in row] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in text)) if text else len(c) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in text]
    return "\n".join(lines)


def report(name: str, figures: dict, table: str, as_json: bool) -> None:
    """Print a benchmark's result: the table and machine, or one JSON object."""
    machine = machine_info()
    if as_json:
        print(json.dumps({"benchmark": name, "machine": machine, **figures}, indent=2, default=float))
        return
    print(f"# afrg bench {name}")
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, {machine['memory_gib']} GiB, "
          f"{machine['os']}, Python {machine['python']}")
    print(table)


def _run(argv: list[str]) -> int:
    benches = {ep.name: ep for ep in entry_points(group="afrg.bench")}
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: afrg bench NAME [--json] [options]\n\nbenchmarks: " + ", ".join(sorted(benches)))
        return 0 if argv else 2
    if argv[0] not in benches:
        print(f"afrg bench: unknown benchmark {argv[0]!r}; known: {', '.join(sorted(benches))}", file=sys.stderr)
        return 2
    return int(benches[argv[0]].load()(argv[1:]) or 0)


COMMAND = Command("benchmarks (transport, ...): p50/p99 figures and the machine", _run)
