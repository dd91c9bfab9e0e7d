"""Test-wide fixtures: loopback Zenoh endpoints and processes stopped by PID."""

from __future__ import annotations

import os

import pytest

from afrg_shared.procs import ManagedProcess, free_port

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def endpoint() -> str:
    """A fresh tcp/127.0.0.1:<free port> Zenoh endpoint."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def processes(tmp_path):
    """Start processes with ``processes.start(name, argv)``; all are stopped by PID at the end."""

    class _Procs:
        def __init__(self) -> None:
            self.started: list[ManagedProcess] = []

        def start(self, name: str, argv: list[str], env: dict | None = None) -> ManagedProcess:
            proc = ManagedProcess(name, argv, log_dir=tmp_path / "logs", env=env)
            self.started.append(proc)
            return proc

    procs = _Procs()
    yield procs
    for proc in procs.started:
        proc.stop(timeout_s=5.0)
