"""``afrg robot-sim``: argument parsing only; the work is in :func:`afrg_robot_sim.service.main`."""

from __future__ import annotations

from afrg_shared.cli import Command, service_parser


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _deep_merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def load_service_config(argv: list[str]):
    """Parse ``argv`` into a :class:`~afrg_robot_sim.service.RobotSimConfig`."""
    from afrg_shared.config import load_config, read_toml

    from .service import RobotSimConfig

    parser = service_parser("afrg robot-sim", "Simulated grinding cell (MuJoCo UR5 + tool + "
                            "workpiece + sound) on Zenoh, lock-step or real time.")
    parser.add_argument("--scenario", metavar="FILE",
                        help="scenario TOML (material, disc_sharpness, ambient_noise_db, mic_gain_db, "
                             "seed, ...): becomes [robot_sim.scenario]")
    parser.add_argument("--max-ticks", type=int, help="stop after this tick")
    parser.add_argument("--max-sim-time", type=float, metavar="SECONDS",
                        help="stop at this simulated time")
    args = parser.parse_args(argv)
    data: dict = read_toml(args.config) if args.config else {}
    if args.scenario:
        data = _deep_merge(data, {"robot_sim": {"scenario": read_toml(args.scenario)}})
    overrides = list(args.set)
    if args.cell:
        overrides.append(f"cell={_toml_str(args.cell)}")
    if args.connect:
        overrides.append("zenoh.connect=[" + ",".join(map(_toml_str, args.connect)) + "]")
    if args.listen:
        overrides.append("zenoh.listen=[" + ",".join(map(_toml_str, args.listen)) + "]")
    if args.max_ticks is not None:
        overrides.append(f"robot_sim.max_ticks={args.max_ticks}")
    if args.max_sim_time is not None:
        overrides.append(f"robot_sim.max_sim_time_s={args.max_sim_time}")
    return load_config(RobotSimConfig, data=data, overrides=overrides)


def _run(argv: list[str]) -> int:
    from .service import main

    return main(load_service_config(argv))


COMMAND = Command("simulated grinding cell (MuJoCo UR5, tool, workpiece, sound): lock-step or real time", _run)
