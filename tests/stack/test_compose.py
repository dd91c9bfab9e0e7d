"""docker-compose.yml is valid, every service it runs exists, and shutdown is quick."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from afrg_shared.procs import afrg_argv

ROOT = Path(__file__).resolve().parents[2]


def compose_binary() -> str:
    found = shutil.which("docker-compose", path=str(Path(sys.executable).parent)) or shutil.which("docker-compose")
    if not found:
        pytest.fail("docker-compose (PyPI compose-go) is not installed: it is in requirements-dev.txt")
    return found


def rendered(*files: str) -> dict:
    args = [compose_binary()]
    for f in files:
        args += ["-f", str(ROOT / f)]
    out = subprocess.run(args + ["config", "--format", "json"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.parametrize("files", [("docker-compose.yml",), ("docker-compose.yml", "docker-compose.host.yml")])
def test_compose_files_validate(files):
    args = [compose_binary()]
    for f in files:
        args += ["-f", str(ROOT / f)]
    out = subprocess.run(args + ["config", "-q"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_every_service_has_a_dockerfile_init_and_a_real_afrg_command():
    config = rendered("docker-compose.yml")
    services = config["services"]
    assert {"router", "robot_sim", "audio", "estimator", "controller", "telemetry", "job"} <= set(services)
    for name, svc in services.items():
        assert svc.get("init") is True, f"{name}: without init, PID 1 ignores SIGTERM"
        dockerfile = ROOT / svc["build"]["dockerfile"] if "build" in svc else None
        if dockerfile is not None:
            assert dockerfile.exists(), f"{name}: {dockerfile} missing"
            assert "ARG BASE_IMAGE" in dockerfile.read_text()
        command = svc["command"][0]
        help_run = subprocess.run(afrg_argv(command, "--help"), capture_output=True, text=True, timeout=120)
        assert help_run.returncode == 0, f"{name}: `afrg {command} --help` failed: {help_run.stderr[-500:]}"


def test_host_override_keeps_every_endpoint_on_loopback():
    config = rendered("docker-compose.yml", "docker-compose.host.yml")
    for name, svc in config["services"].items():
        assert svc.get("network_mode") == "host", name
        connect = (svc.get("environment") or {}).get("AFRG_ZENOH_CONNECT")
        if name != "router":
            assert connect.startswith("tcp/127.0.0.1:"), (name, connect)
    assert "tcp/127.0.0.1:" in " ".join(config["services"]["router"]["command"])
