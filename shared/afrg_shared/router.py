"""``afrg router``: a Zenoh router in a tiny Python process (there is no zenohd on PyPI)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .cli import Command, config_from_args, service_parser
from .config import RuntimeSettings, ZenohSettings, section
from .runtime import Service, configure_logging

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class RouterConfig(RuntimeSettings):
    zenoh: ZenohSettings = section(lambda: ZenohSettings(mode="router", listen=[DEFAULT_ROUTER_ENDPOINT]))


def main(config: RouterConfig) -> int:
    """Run a router until SIGTERM/SIGINT."""
    if config.zenoh.mode != "router":
        config = dataclasses.replace(config, zenoh=dataclasses.replace(config.zenoh, mode="router"))
    with Service("router", config) as svc:
        svc.log.info("zenoh router listening on %s", ", ".join(config.zenoh.listen) or "(nothing)")
        svc.wait()
    return 0


def _run(argv: list[str]) -> int:
    args = service_parser("afrg router", "Run a Zenoh router for the cell.").parse_args(argv)
    config = config_from_args(RouterConfig, args, extra_overrides=['zenoh.mode="router"'])
    configure_logging(config.log_level)
    return main(config)


COMMAND = Command("Zenoh router for a cell (discovery for multi-process and multi-host runs)", _run)
