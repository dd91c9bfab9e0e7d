"""Running ``afrg up`` as a user runs it: its own process, on a free loopback router port."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for


@dataclass
class UpRun:
    summary: dict
    log: str
    out: Path
    endpoint: str


def run_afrg_up(tmp_path: Path, *args: str, timeout_s: float = 540.0) -> UpRun:
    """``afrg up ARGS --router-listen <free port> --out TMP/up``; asserts it exits 0."""
    out = tmp_path / "up"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = ManagedProcess("afrg-up", afrg_argv("up", *args, "--router-listen", endpoint, "--out", str(out)),
                          log_dir=tmp_path / "logs")
    try:
        assert wait_for(lambda: not proc.alive(), timeout_s, 0.5), f"afrg up did not finish:\n{proc.output()[-3000:]}"
        log = proc.output()
        assert proc.popen.returncode == 0, log[-3000:]
    finally:
        proc.stop()
    return UpRun(json.loads((out / "summary.json").read_text()), log, out, endpoint)
