"""Configuration: file, environment and overrides merge in that order; errors name the field."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from afrg_shared.config import ConfigError, RuntimeSettings, load_config, section, setting
from afrg_shared.router import RouterConfig


@dataclass(frozen=True)
class ToolSettings:
    disc_radius_m: float = setting(0.0125, lo=0.002, hi=0.05)
    material: str = setting("aa6061", choices=("aa6061", "sus304"))
    trials: int = setting(5, lo=1, hi=100)
    enabled: bool = setting(True)


@dataclass(frozen=True)
class ToolConfig(RuntimeSettings):
    tool: ToolSettings = section(ToolSettings)


def test_defaults_apply_without_any_source():
    cfg = load_config(ToolConfig, env={})
    assert cfg.tool.disc_radius_m == 0.0125 and cfg.cell == "cell0"
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.multicast_scouting is False


def test_file_then_environment_then_overrides(tmp_path):
    path = tmp_path / "cell.toml"
    path.write_text('cell = "west"\n[tool]\ndisc_radius_m = 0.01\ntrials = 3\n'
                    '[controller]\nanything = "belongs to another program"\n')
    env = {"AFRG_TOOL_TRIALS": "7", "AFRG_TOOL_DISC_RADIUS_M": "0.02"}
    cfg = load_config(ToolConfig, file=path, env=env, overrides=["tool.disc_radius_m=0.03"])
    assert cfg.cell == "west"
    assert cfg.tool.trials == 7  # environment beats the file
    assert cfg.tool.disc_radius_m == 0.03  # the command line beats the environment


def test_zenoh_endpoints_come_from_comma_separated_environment():
    env = {"AFRG_ZENOH_CONNECT": "tcp/127.0.0.1:7447, tcp/127.0.0.1:7448", "AFRG_ZENOH_LISTEN": "tcp/127.0.0.1:9000"}
    cfg = load_config(ToolConfig, env=env)
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:9000"]


@pytest.mark.parametrize("override, fragment", [
    ("tool.disc_radius_m=0.5", "tool.disc_radius_m = 0.5 is out of range [0.002, 0.05]"),
    ("tool.material='steel'", "tool.material = 'steel' is not one of ['aa6061', 'sus304']"),
    ("tool.trials=2.5", "tool.trials = 2.5 must be an integer"),
    ("tool.enabled=3", "tool.enabled = 3 must be true or false"),
    ("tool.radius=1", "unknown setting tool.radius"),
    ("time.control_rate_hz=-5", "time.control_rate_hz = -5.0 is out of range"),
    ("zenoh.connect=['127.0.0.1:7447']", "zenoh.connect endpoint '127.0.0.1:7447'"),
    ("cell='a/b'", "cell"),
    ("zenoh.mode='client'", "zenoh.connect: a client needs the endpoint of a router"),
])
def test_errors_name_the_field_value_and_range(override, fragment):
    with pytest.raises(ConfigError) as err:
        load_config(ToolConfig, env={}, overrides=[override])
    assert fragment in str(err.value)


def test_environment_errors_name_the_variable():
    with pytest.raises(ConfigError, match=r"tool.trials \(from \$AFRG_TOOL_TRIALS\)"):
        load_config(ToolConfig, env={"AFRG_TOOL_TRIALS": "many"})


def test_bad_toml_file_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[tool\n")
    with pytest.raises(ConfigError, match="broken.toml"):
        load_config(ToolConfig, file=path, env={})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(ToolConfig, file=tmp_path / "missing.toml", env={})


def test_section_defaults_of_a_derived_config_are_kept():
    cfg = load_config(RouterConfig, env={})
    assert cfg.zenoh.mode == "router" and cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
    cfg = load_config(RouterConfig, env={}, overrides=["zenoh.listen=['tcp/127.0.0.1:9999']"])
    assert cfg.zenoh.mode == "router" and cfg.zenoh.listen == ["tcp/127.0.0.1:9999"]


def test_check_settings_holds_directly_constructed_dataclasses_to_the_same_bounds():
    from afrg_shared.config import check_settings

    check_settings(ToolConfig())
    with pytest.raises(ConfigError, match=r"tool.disc_radius_m = 1.0 is out of range"):
        check_settings(ToolConfig(tool=ToolSettings(disc_radius_m=1.0)))
    with pytest.raises(ConfigError, match=r"trials = 'x' must be an integer"):
        check_settings(ToolSettings(trials="x"))


def test_a_client_that_is_told_to_listen_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match="zenoh.listen: a client listens nowhere"):
        load_config(ToolConfig, env={}, overrides=["zenoh.mode='client'", "zenoh.connect=['tcp/127.0.0.1:7447']",
                                                   "zenoh.listen=['tcp/127.0.0.1:9000']"])


def test_the_zenoh_mode_option_makes_a_service_a_client_of_its_router():
    from afrg_shared.cli import config_from_args, service_parser

    args = service_parser("afrg x", "").parse_args(["--connect", "tcp/127.0.0.1:7447", "--zenoh-mode", "client"])
    cfg = config_from_args(ToolConfig, args)
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.zenoh.listen == []
