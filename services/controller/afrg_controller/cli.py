"""Command lines: ``afrg controller`` (the service) and ``afrg grind`` (submit a job and wait).

Only argument parsing lives here; heavy imports happen inside the run functions so that
``afrg --help`` stays fast.
"""

from __future__ import annotations

import argparse

from afrg_shared.cli import Command, config_from_args, service_parser


def _run_controller(argv: list[str]) -> int:
    parser = service_parser("afrg controller", "Hybrid force/position controller, job runner and safety.")
    parser.add_argument("--feedback", choices=("acoustic", "baseline", "ft"),
                        help="force feedback source (controller.feedback)")
    args = parser.parse_args(argv)
    from .config import ControllerConfig
    from .service import main

    extra = [f'controller.feedback="{args.feedback}"'] if args.feedback else []
    return main(config_from_args(ControllerConfig, args, extra))


def grind_parser() -> argparse.ArgumentParser:
    parser = service_parser("afrg grind", "Submit a grinding job to a running stack and wait for its result.")
    parser.add_argument("job", nargs="?", default="fixed-point", choices=("fixed-point", "line", "trials", "calibrate"),
                        help="calibrate: the few-shot calibration protocol, ramped and stepped passes from 1 N up "
                             "to --force (default 7 N), --duration in contact in all (default 60 s); run it under "
                             "F/T feedback and record it for afrg calibrate (docs/estimator.md)")
    parser.add_argument("--force", type=float, default=0.0, metavar="N",
                        help="target normal force (default: the controller's controller.target_force_n)")
    parser.add_argument("--ramp-s", type=float, default=0.0, metavar="S",
                        help="ramp the target up from contact over S seconds (the paper's continuous "
                             "dataset mode; default 0: the target from contact on)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="time in contact per point (fixed-point, trials; default 10 s), in all (calibrate; "
                             "default 60 s)")
    parser.add_argument("--feed-rate", type=float, default=0.002, metavar="M_S", help="line feed rate v_f")
    parser.add_argument("--length", type=float, default=0.05, metavar="M", help="line length along +x")
    parser.add_argument("--points", default="", metavar="M,M,...",
                        help="points along the edge, metres from its start (line: its start)")
    parser.add_argument("--repetitions", type=int, default=1, help="rounds over the points (trials)")
    parser.add_argument("--job-id", default="", help="name of the job (default: assigned by the controller)")
    parser.add_argument("--wait-ready", type=float, default=0.0, metavar="S",
                        help="keep asking for up to S seconds while no controller answers (a stack still starting)")
    parser.add_argument("--timeout", type=float, default=600.0, metavar="S",
                        help="give up waiting for the result after this many wall-clock seconds")
    parser.add_argument("--stop", metavar="JOB_ID", nargs="?", const="", default=None,
                        help="stop the running job (or JOB_ID) instead of starting one")
    parser.add_argument("--status", metavar="JOB_ID", nargs="?", const="", default=None,
                        help="print the status of the running job (or JOB_ID) and exit")
    parser.add_argument("--json", action="store_true", help="print the final JobStatus as JSON")
    return parser


def _run_grind(argv: list[str]) -> int:
    args = grind_parser().parse_args(argv)
    from afrg_shared.config import RuntimeSettings

    from .grind import GrindArgs, run_grind

    settings = config_from_args(RuntimeSettings, args)
    try:
        points = tuple(float(p) for p in args.points.split(",") if p.strip())
    except ValueError:
        print(f"afrg grind: --points {args.points!r} must be comma-separated numbers (metres)")
        return 2
    return run_grind(settings, GrindArgs(job=args.job, target_force_n=args.force, ramp_s=args.ramp_s,
                                         duration_s=args.duration if args.duration is not None
                                         else 60.0 if args.job == "calibrate" else 10.0,
                                         feed_rate_m_s=args.feed_rate, length_m=args.length, points_m=points,
                                         repetitions=args.repetitions, job_id=args.job_id,
                                         timeout_s=args.timeout, ready_timeout_s=args.wait_ready, stop=args.stop, status=args.status,
                                         as_json=args.json))


COMMAND = Command("hybrid force/position controller, jobs and safety (service)", _run_controller)
GRIND_COMMAND = Command("submit a grinding job to a running stack and wait for the result", _run_grind)
