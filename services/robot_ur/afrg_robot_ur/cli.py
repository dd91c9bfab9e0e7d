"""``afrg robot-ur``: argument parsing only; the work is in :func:`afrg_robot_ur.service.main`."""

from __future__ import annotations

from afrg_shared.cli import Command, config_from_args, service_parser, toml_str


def load_service_config(argv: list[str]):
    """Parse ``argv`` into a :class:`~afrg_robot_ur.config.RobotUrConfig`."""
    from .config import BACKENDS, RobotUrConfig

    parser = service_parser("afrg robot-ur", "A real UR arm (ur_rtde) and ATI NetFT/Axia F/T sensor in place "
                            "of robot_sim: same keys and messages, real time only.")
    parser.add_argument("--backend", choices=BACKENDS, help="robot_ur.backend: rtde (the hardware) or fake")
    parser.add_argument("--robot-host", metavar="HOST", help="robot_ur.arm.host: the UR controller")
    parser.add_argument("--netft-host", metavar="HOST", help="robot_ur.netft.host: the F/T sensor")
    parser.add_argument("--max-run-s", type=float, metavar="SECONDS", help="stop after this long")
    args = parser.parse_args(argv)
    overrides = []
    if args.backend:
        overrides.append(f"robot_ur.backend={toml_str(args.backend)}")
    if args.robot_host:
        overrides.append(f"robot_ur.arm.host={toml_str(args.robot_host)}")
    if args.netft_host:
        overrides.append(f"robot_ur.netft.host={toml_str(args.netft_host)}")
    if args.max_run_s is not None:
        overrides.append(f"robot_ur.max_run_s={args.max_run_s}")
    return config_from_args(RobotUrConfig, args, overrides)


def _run(argv: list[str]) -> int:
    from .service import main

    return main(load_service_config(argv))


COMMAND = Command("real UR arm (RTDE) + ATI NetFT/Axia F/T sensor in place of robot_sim (real time; --backend fake)",
                  _run)
