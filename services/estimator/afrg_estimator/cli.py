"""Commands: ``afrg estimator``, ``afrg train`` and ``afrg dataset``. Parsing only; work is elsewhere."""

from __future__ import annotations

import argparse
import sys

from afrg_shared.cli import Command, config_from_args, service_parser
from afrg_shared.config import ConfigError, load_config, to_dict


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


# --------------------------------------------------------------------------------------------
# afrg estimator


def _run_estimator(argv: list[str]) -> int:
    if argv and argv[0] == "swap":  # afrg estimator swap: a client of the running service
        from .swap import main as swap_main

        return int(swap_main(list(argv[1:])))
    from afrg_shared.runtime import configure_logging

    from .modelfile import ModelFileError
    from .service import EstimatorConfig, main

    parser = service_parser("afrg estimator", "Estimate the normal force from PSD frames (PSDRegNet or baseline). "
                            "`afrg estimator swap --model PATH` loads another model into a running one.")
    parser.add_argument("--model", metavar="PATH", help="model file written by `afrg train`")
    parser.add_argument("--kind", choices=("psdregnet", "baseline"), help="which estimator to run")
    parser.add_argument("--cells", metavar="CELLS", help="serve many cells: a glob such as 'cell*' or a comma-"
                        "separated list of names and globs (estimator.cells; default: --cell alone)")
    args = parser.parse_args(argv)
    extra = []
    if args.cells:
        extra.append("estimator.cells=[" + ",".join(_toml_str(c.strip()) for c in args.cells.split(",")) + "]")
    if args.model:
        extra.append(f"estimator.model_path={_toml_str(args.model)}")
    if args.kind:
        extra.append(f"estimator.kind={_toml_str(args.kind)}")
    config = config_from_args(EstimatorConfig, args, extra_overrides=extra)
    configure_logging(config.log_level)
    try:
        return main(config)
    except (ModelFileError, ValueError) as exc:
        print(f"afrg estimator: {exc}", file=sys.stderr)
        return 2


COMMAND = Command("force estimator service: PSD frames -> force estimates (psdregnet|baseline)", _run_estimator)


# --------------------------------------------------------------------------------------------
# afrg train


def _run_train(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg train", description="Train PSDRegNet (and fit the baseline) "
                                     "on a recorded dataset; write one model file.")
    parser.add_argument("--dataset", required=True, metavar="PATH", help="dataset directory (or one trial file)")
    parser.add_argument("--out", required=True, metavar="MODEL", help="model file to write")
    parser.add_argument("--config", metavar="FILE", help="TOML file with a [train] section")
    parser.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                        help="override a setting, e.g. --set train.epochs=10 (repeatable)")
    parser.add_argument("--seed", type=int, help="shortcut for --set train.seed=N")
    parser.add_argument("--threads", type=int, help="intra-op threads (shortcut for train.intra_op_threads)")
    parser.add_argument("--window-s", type=float, default=0.1, help="encoder window (s); default 0.1")
    parser.add_argument("--control-rate-hz", type=float, default=100.0, help="encoder frame rate; default 100")
    parser.add_argument("--f-start-hz", type=float, default=250.0, help="first PSD bin (Hz); default 250")
    parser.add_argument("--n-bins", type=int, default=35, help="PSD bins; default 35")
    parser.add_argument("--stack-len", type=int, default=40, help="frames per stack (n); default 40")
    parser.add_argument("--free-speed", action="store_true",
                        help="train on frames relative to each trial's free-running tool speed (audio.free_speed "
                             "with correct = true); the model then wants that encoding live (docs/audio.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    if args.threads is not None:
        overrides.append(f"train.intra_op_threads={args.threads}")
    from .train import TrainConfig

    config = load_config(TrainConfig, file=args.config, overrides=overrides)

    from .dataset import DatasetError, trial_files, read_trial
    from .modelfile import ModelFileError
    from .modelfile import FREE_SPEED_KEY
    from .train import dataset_free_speed_hz, dataset_manifest, stacks_from_dataset, train_and_save

    try:
        from afrg_audio.encoder import EncoderSettings
    except ImportError as exc:
        print(f"afrg train: the audio encoder (afrg_audio.encoder) is not available: {exc}", file=sys.stderr)
        return 2
    try:
        first = read_trial(trial_files(args.dataset)[0])
        encoder = EncoderSettings(sample_rate_hz=first.audio_sample_rate_hz, window_s=args.window_s,
                                  control_rate_hz=args.control_rate_hz, f_start_hz=args.f_start_hz,
                                  n_bins=args.n_bins)
        referenced = None
        if args.free_speed:
            from afrg_audio.free_speed import FreeSpeedSettings

            referenced = FreeSpeedSettings(measure=True, correct=True)
        stacks = stacks_from_dataset(args.dataset, encoder, args.stack_len, referenced)
        print(f"afrg train: {len(stacks)} stacks from {len(stacks.trial_names)} trials", file=sys.stderr)
        free_hz = dataset_free_speed_hz(args.dataset, encoder)
        extra = {"dataset_path": str(args.dataset), "free_speed_hz": free_hz,
                 "dataset_manifest": dataset_manifest(args.dataset)}
        if referenced is not None:
            extra[FREE_SPEED_KEY] = to_dict(referenced)
        path, result = train_and_save(stacks, args.out, encoder, config.train, progress=not args.no_progress,
                                      extra_metadata=extra)
    except (DatasetError, ModelFileError, ValueError) as exc:
        print(f"afrg train: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}: train loss {result.final_train_loss:.4f}, val loss {result.final_val_loss:.4f} "
          f"(z-scored MSE), {result.seconds:.1f} s")
    if referenced is not None:
        print(f"trained on frames relative to the free speed (nominal {referenced.nominal_hz:.2f} Hz): run it with "
              "audio.free_speed.measure = correct = true (afrg up --free-speed); afrg evaluate does so by itself")
    elif free_hz is not None:
        print(f"the training cell's free-running speed: {free_hz:.2f} Hz (metadata free_speed_hz; to encode "
              f"relative to it, set audio.free_speed.nominal_hz = {free_hz:.2f})")
    return 0


TRAIN_COMMAND = Command("train PSDRegNet with the paper's settings on a dataset; write a model file", _run_train)


# --------------------------------------------------------------------------------------------
# afrg dataset


def _run_dataset(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg dataset", description="Labelled grinding datasets.")
    sub = parser.add_subparsers(dest="action", required=True)
    imp = sub.add_parser("import", help="import a real recording: WAV + CSV (timestamp_s,force_n)")
    imp.add_argument("--wav", required=True, metavar="FILE")
    imp.add_argument("--force-csv", required=True, metavar="FILE")
    imp.add_argument("--out", required=True, metavar="PATH", help="dataset directory (created if missing)")
    imp.add_argument("--name", help="trial name (default: the WAV file's stem)")
    imp.add_argument("--audio-start-s", type=float, default=0.0,
                     help="time of the first WAV sample on the CSV clock (default 0)")
    imp.add_argument("--channel", type=int, default=0, help="WAV channel of the contact microphone")
    imp.add_argument("--target-force-n", type=float, default=float("nan"))
    info = sub.add_parser("info", help="list the trials of a dataset")
    info.add_argument("path")
    sub.add_parser("collect", add_help=False,
                   help="record the paper's dataset on the simulated cell (F/T control; needs afrg_stack)")
    sub.add_parser("record", add_help=False,
                   help="record trials from a running cell over Zenoh (audio/raw, force/measured, robot/state, "
                        "job/events): one trial per job pass")
    if argv and argv[0] == "collect":  # its options belong to afrg_stack.collect
        return _run_collect(list(argv[1:]))
    if argv and argv[0] == "record":  # its options belong to afrg_estimator.record
        from .record import main as record_main

        return int(record_main(list(argv[1:])))
    args = parser.parse_args(argv)

    from .dataset import DatasetError, import_recording, iter_trials

    try:
        if args.action == "import":
            path = import_recording(args.wav, args.force_csv, args.out, name=args.name,
                                    audio_start_time_s=args.audio_start_s, channel=args.channel,
                                    target_force_n=args.target_force_n)
            print(f"wrote {path}")
            return 0
        if args.action == "info":
            total = 0.0
            for t in iter_trials(args.path):
                total += t.duration_s
                print(f"{t.name:<24} {t.mode:<12} target {t.target_force_n:5.2f} N  {t.duration_s:7.2f} s  "
                      f"{t.audio_sample_rate_hz} Hz  {t.force_t_s.size} force samples")
            print(f"total {total:.1f} s")
            return 0
    except DatasetError as exc:
        print(f"afrg dataset {args.action}: {exc}", file=sys.stderr)
        return 2
    return 2  # not reached: argparse requires an action


def _stack_module(name: str, what: str):
    """``afrg_stack.<name>`` (simulator + controller), or None after printing why it is missing."""
    import importlib

    try:
        return importlib.import_module(f"afrg_stack.{name}")
    except ImportError as exc:
        print(f"{what} needs the simulated cell and the controller (the afrg-stack package with afrg-robot-sim "
              f"and afrg-controller, which need mujoco and pinocchio); it is not importable here: {exc}. "
              "Install the whole workspace (./dev install) or use recorded data.", file=sys.stderr)
        return None


def _run_collect(argv: list[str]) -> int:
    module = _stack_module("collect", "afrg dataset collect")
    return 2 if module is None else int(module.main(argv))


DATASET_COMMAND = Command("labelled datasets: collect on the simulated cell, record a running cell, import a WAV + "
                          "force CSV, list trials",
                          _run_dataset)

# --------------------------------------------------------------------------------------------
# afrg evaluate


def _run_evaluate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="afrg evaluate", description="PSDRegNet vs the baseline on held-out "
                                     "trials: RMSE/MAE/bias, per-level RMSE, the paper's three plots, metrics.json. "
                                     "Without --dataset the held-out trials are simulated (F/T control, new seeds: "
                                     "10 s fixed points and a 90 s line at 2, 3, 4 N).")
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--model", metavar="MODEL", help="model file (default: the shipped model)")
    parser.add_argument("--dataset", metavar="DIR", help="recorded held-out trials (e.g. a real recording)")
    parser.add_argument("--scenario", metavar="FILE", help="base scenario of the simulated held-out trials "
                        "(default: AA6061, new disc, factory noise)")
    parser.add_argument("--seed", type=int, help="seed of the simulated held-out trials (default 0)")
    parser.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                        help="simulated trials, e.g. --set heldout.line_s=30 --set heldout.points_per_level=2")
    parser.add_argument("--shift", metavar="SUITE", help="held-out trials on shifted cells: supply | tool | drift | disc | mount | factory | "
                        "material | wear | clock | all "
                        "(shifts.json, shifts.png; with --free-speed both encodings side by side)")
    parser.add_argument("--free-speed", action="store_true",
                        help="encode the frames relative to the tool's free-running speed, measured in each "
                             "trial's free phases (audio.free_speed, docs/audio.md)")
    parser.add_argument("--calibrate-s", type=float, default=0.0, metavar="S",
                        help="simulated trials: also simulate S s of the calibration job (afrg grind calibrate) on "
                             "each evaluated cell, calibrate the model on it (afrg calibrate; --set calibrate.x=..) "
                             "and report the calibrated RMSE beside the uncalibrated one (calibrated_rmse_n)")
    parser.add_argument("--no-plots", action="store_true")
    args = parser.parse_args(argv)
    from .modelfile import default_model_path

    free_speed = None
    if args.free_speed:
        from afrg_audio.free_speed import FreeSpeedSettings

        free_speed = FreeSpeedSettings(measure=True, correct=True)

    model = args.model or default_model_path()
    if model is None:
        print("afrg evaluate: no --model given and no shipped model is installed", file=sys.stderr)
        return 2
    if args.shift:
        if args.dataset:
            print("afrg evaluate: --shift simulates its own cells; it takes no --dataset (--scenario is its "
                  "nominal cell)", file=sys.stderr)
            return 2
        module = _stack_module("shifts", "afrg evaluate --shift (simulated shifted cells)")
        if module is None:
            return 2
        return int(module.main(args.shift, model_path=str(model), out=args.out, seed=args.seed, argv=args.set,
                               free_speed=free_speed, scenario=args.scenario, calibrate_s=args.calibrate_s))
    if not args.dataset:
        module = _stack_module("heldout", "afrg evaluate without --dataset (simulated held-out trials)")
        if module is None:
            return 2
        return int(module.main(args.set, model_path=str(model), out=args.out, scenario=args.scenario,
                               seed=args.seed, plots=not args.no_plots, free_speed=free_speed,
                               calibrate_s=args.calibrate_s))
    if args.scenario or args.seed is not None or args.set or args.calibrate_s:
        print("afrg evaluate: --scenario/--seed/--set/--calibrate-s describe simulated trials; they do not apply to "
              "--dataset (calibrate a model on a recording with afrg calibrate)", file=sys.stderr)
        return 2

    from .dataset import DatasetError
    from .evaluate import evaluate_dataset, format_summary
    from .modelfile import ModelFileError

    try:
        summary = evaluate_dataset(model, args.dataset, args.out, plots=not args.no_plots, free_speed=free_speed)
    except (DatasetError, ModelFileError, ValueError) as exc:
        print(f"afrg evaluate: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    print(f"wrote {args.out}/metrics.json")
    return 0


# --------------------------------------------------------------------------------------------
# afrg calibrate


def _run_calibrate(argv: list[str]) -> int:
    if "--live" in argv:  # the whole loop on a running cell: its own options
        from .calibrate_live import main as live_main

        return int(live_main([a for a in argv if a != "--live"]))
    parser = argparse.ArgumentParser(prog="afrg calibrate", description="Adapt a model to a new cell from a "
                                     "short F/T-labelled recording of it (the calibration job, afrg grind calibrate, "
                                     "recorded by afrg dataset record); write a new model file (docs/estimator.md, "
                                     "\"Calibration\"). --live runs the job, records, calibrates and swaps the "
                                     "running estimator in one command (afrg calibrate --live --help).")
    parser.add_argument("--model", metavar="BASE", help="base model file (default: the shipped model)")
    parser.add_argument("--dataset", required=True, metavar="DIR", help="the calibration recording")
    parser.add_argument("--out", required=True, metavar="MODEL", help="calibrated model file to write")
    parser.add_argument("--config", metavar="FILE", help="TOML file with a [calibrate] section")
    parser.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                        help="override a setting, e.g. --set calibrate.method='\"head\"' (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    from .calibrate import CalibrateConfig, calibrate_file, format_record
    from .dataset import DatasetError
    from .modelfile import ModelFileError, default_model_path

    base = args.model or default_model_path()
    if base is None:
        print("afrg calibrate: no --model given and no shipped model is installed", file=sys.stderr)
        return 2
    try:
        settings = load_config(CalibrateConfig, file=args.config, overrides=args.set).calibrate
        path, record = calibrate_file(base, args.dataset, args.out, settings, progress=not args.no_progress)
    except (ConfigError, DatasetError, ModelFileError, ValueError) as exc:  # CalibrationRefused: a ValueError
        print(f"afrg calibrate: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}: {format_record(record)}")
    return 0


CALIBRATE_COMMAND = Command("adapt a model to a new cell from a minute of F/T-labelled recording (--live: run the "
                            "calibration job, record, calibrate and hot-swap the running estimator)", _run_calibrate)


EVALUATE_COMMAND = Command("evaluate PSDRegNet and the baseline on held-out trials (metrics.json + plots)",
                           _run_evaluate)

__all__ = ["CALIBRATE_COMMAND", "EVALUATE_COMMAND", "COMMAND", "TRAIN_COMMAND", "DATASET_COMMAND", "ConfigError"]
