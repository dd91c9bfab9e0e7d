"""The single `afrg` entry point."""

from __future__ import annotations

import subprocess

from afrg_shared.procs import afrg_argv


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(afrg_argv(*args), capture_output=True, text=True, timeout=120)


def test_help_lists_every_service_command():
    out = run("--help")
    assert out.returncode == 0
    for name in ("router", "robot-sim", "audio", "estimator", "controller", "bench"):
        assert f"  {name}" in out.stdout


def test_unknown_command_fails_with_the_known_ones():
    out = run("frobnicate")
    assert out.returncode == 2 and "router" in out.stderr


def test_configuration_errors_exit_2_naming_the_field():
    out = run("router", "--set", "time.control_rate_hz=0")
    assert out.returncode == 2
    assert "time.control_rate_hz = 0.0 is out of range" in out.stderr


def test_bench_lists_its_benchmarks():
    out = run("bench", "--help")
    assert out.returncode == 0 and "transport" in out.stdout
