"""The ``afrg`` command: one entry point, subcommands contributed by the installed packages.

Each package lists its subcommands under the ``afrg.commands`` entry-point group; an entry
points at a :class:`Command`. Modules behind an entry point import nothing heavy at module
level, so ``afrg --help`` stays fast and a missing optional package only disables its command.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable, Mapping, Sequence, TypeVar

from .config import ZENOH_MODES, ConfigError, RuntimeSettings, load_config

T = TypeVar("T", bound=RuntimeSettings)


@dataclass(frozen=True)
class Command:
    """One ``afrg`` subcommand: a one-line help and ``run(argv) -> exit code``."""

    help: str
    run: Callable[[list[str]], int]


def _commands(group: str = "afrg.commands") -> dict[str, object]:
    return {ep.name: ep for ep in sorted(entry_points(group=group), key=lambda e: e.name)}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not argv or argv[0] in ("-h", "--help", "help"):
        print("usage: afrg COMMAND [options]   (afrg COMMAND --help for its options)\n")
        print("commands:")
        for name, ep in commands.items():
            try:
                help_text = ep.load().help
            except Exception as exc:  # a package whose dependencies are missing
                help_text = f"(unavailable: {exc})"
            print(f"  {name:<12} {help_text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"afrg: unknown command {name!r}; known: {', '.join(commands)}", file=sys.stderr)
        return 2
    command: Command = commands[name].load()
    try:
        return int(command.run(rest) or 0)
    except ConfigError as exc:
        print(f"afrg {name}: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def service_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """Argument parser with the options every service shares."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", metavar="FILE", help="TOML configuration file")
    parser.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                        help="override one setting, e.g. --set time.control_rate_hz=500 (repeatable)")
    parser.add_argument("--cell", help="robot cell name (default cell0)")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", choices=ZENOH_MODES,
                        help="peer (default) or client: a service on another host than the router is best "
                             "a client, whose link to the router Zenoh re-opens after any partition "
                             "(docs/multihost.md)")
    return parser


def config_from_args(cls: type[T], args: argparse.Namespace, extra_overrides: Sequence[str] = (),
                     data: Mapping[str, Any] | None = None) -> T:
    """Load ``cls`` from ``--config``, ``data`` (tables laid over the file, e.g. a scenario
    file), the environment, ``--set`` and the shortcut options."""
    overrides = list(args.set)
    if args.cell:
        overrides.append(f"cell={toml_str(args.cell)}")
    if args.connect:
        overrides.append("zenoh.connect=[" + ",".join(map(toml_str, args.connect)) + "]")
    if args.listen:
        overrides.append("zenoh.listen=[" + ",".join(map(toml_str, args.listen)) + "]")
    if getattr(args, "zenoh_mode", None):
        overrides.append(f"zenoh.mode={toml_str(args.zenoh_mode)}")
    overrides.extend(extra_overrides)
    return load_config(cls, file=args.config, data=data, overrides=overrides)


def toml_str(value: str) -> str:
    """``value`` as a TOML string literal, for building ``--set`` overrides."""
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


if __name__ == "__main__":
    sys.exit(main())
