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


def rendered(*files: str, profiles: tuple[str, ...] = ()) -> dict:
    args = [compose_binary()]
    for f in files:
        args += ["-f", str(ROOT / f)]
    for profile in profiles:
        args += ["--profile", profile]
    out = subprocess.run(args + ["config", "--format", "json"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


REAL_CELL = ("docker-compose.yml", "docker-compose.real-cell.yml")


@pytest.mark.parametrize("files", [("docker-compose.yml",), ("docker-compose.yml", "docker-compose.host.yml"),
                                   REAL_CELL])
def test_compose_files_validate(files):
    args = [compose_binary()]
    for f in files:
        args += ["-f", str(ROOT / f)]
    out = subprocess.run(args + ["config", "-q"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def _check_dockerfiles_init_and_commands(services: dict) -> None:
    for name, svc in services.items():
        assert svc.get("init") is True, f"{name}: without init, PID 1 ignores SIGTERM"
        dockerfile = ROOT / svc["build"]["dockerfile"] if "build" in svc else None
        if dockerfile is not None:
            assert dockerfile.exists(), f"{name}: {dockerfile} missing"
            assert "ARG BASE_IMAGE" in dockerfile.read_text()
        command = svc["command"][0]
        help_run = subprocess.run(afrg_argv(command, "--help"), capture_output=True, text=True, timeout=120)
        assert help_run.returncode == 0, f"{name}: `afrg {command} --help` failed: {help_run.stderr[-500:]}"


def test_every_service_has_a_dockerfile_init_and_a_real_afrg_command():
    services = rendered("docker-compose.yml")["services"]
    assert {"router", "robot_sim", "audio", "estimator", "controller", "telemetry", "job"} <= set(services)
    _check_dockerfiles_init_and_commands(services)


def test_real_cell_override_runs_robot_ur_instead_of_robot_sim_in_real_time_on_the_host_network():
    services = rendered(*REAL_CELL, profiles=("job",))["services"]
    assert "robot_sim" not in services and "robot_ur" in services
    _check_dockerfiles_init_and_commands(services)
    for name, svc in services.items():
        assert svc.get("network_mode") == "host", name  # the arm and the sensor are on the cell's LAN
        if name != "router":
            env = svc["environment"]
            assert env["AFRG_TIME_MODE"] == "realtime", name  # robot_ur refuses lock-step
            assert env["AFRG_ZENOH_CONNECT"].startswith("tcp/127.0.0.1:"), name
            assert "robot_sim" not in (svc.get("depends_on") or {}), name
    for name in ("robot_ur", "audio", "estimator", "controller"):  # the loop: SCHED_FIFO (time.realtime_priority)
        assert services[name]["environment"]["AFRG_TIME_REALTIME_PRIORITY"] == "10", name
        assert services[name].get("cap_add") == ["SYS_NICE"], name
    for name in ("telemetry", "job"):
        assert "AFRG_TIME_REALTIME_PRIORITY" not in services[name]["environment"], name
    assert services["robot_ur"]["build"]["dockerfile"] == "services/robot_ur/Dockerfile"
    assert [v["target"] for v in services["robot_ur"]["volumes"]] == ["/etc/afrg/cell.toml"]
    audio = services["audio"]
    assert audio["command"][:3] == ["audio", "--source", "device:"] and "--publish-raw" in audio["command"]
    assert audio["build"]["args"]["AUDIO_DEVICE"] == "1"
    assert any(d["source"] == "/dev/snd" for d in audio["devices"])
    # no job starts by itself on real hardware
    assert rendered(*REAL_CELL)["services"].keys() == services.keys() - {"job"}


def test_the_cell_file_documented_for_robot_ur_loads_and_runs_real_time(tmp_path):
    from afrg_robot_ur.config import RobotUrConfig
    from afrg_shared.config import load_config

    doc = (ROOT / "docs" / "real-cell.md").read_text()
    section = doc.split("## 3. Configuration", 1)[1]
    toml_text = section.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "cell.toml"
    path.write_text(toml_text)
    config = load_config(RobotUrConfig, file=path, env={})
    assert config.time.mode == "realtime" and config.time.realtime_priority == 10
    assert config.robot_ur.backend == "rtde" and config.robot_ur.arm.host and config.robot_ur.netft.host
    config.robot_ur.check_backend()


def test_host_override_keeps_every_endpoint_on_loopback():
    config = rendered("docker-compose.yml", "docker-compose.host.yml")
    for name, svc in config["services"].items():
        assert svc.get("network_mode") == "host", name
        connect = (svc.get("environment") or {}).get("AFRG_ZENOH_CONNECT")
        if name != "router":
            assert connect.startswith("tcp/127.0.0.1:"), (name, connect)
    assert "tcp/127.0.0.1:" in " ".join(config["services"]["router"]["command"])
