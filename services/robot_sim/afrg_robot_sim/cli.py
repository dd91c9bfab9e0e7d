"""``afrg robot-sim``: argument parsing only; the work is in :func:`afrg_robot_sim.service.main`."""

from __future__ import annotations

from afrg_shared.cli import Command, config_from_args, service_parser


def load_service_config(argv: list[str]):
    """Parse ``argv`` into a :class:`~afrg_robot_sim.service.RobotSimConfig`."""
    from afrg_shared.config import read_toml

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
    data = {"robot_sim": {"scenario": read_toml(args.scenario)}} if args.scenario else None
    overrides = []
    if args.max_ticks is not None:
        overrides.append(f"robot_sim.max_ticks={args.max_ticks}")
    if args.max_sim_time is not None:
        overrides.append(f"robot_sim.max_sim_time_s={args.max_sim_time}")
    return config_from_args(RobotSimConfig, args, overrides, data=data)


def _run(argv: list[str]) -> int:
    from .service import main

    return main(load_service_config(argv))


COMMAND = Command("simulated grinding cell (MuJoCo UR5, tool, workpiece, sound): lock-step or real time", _run)
