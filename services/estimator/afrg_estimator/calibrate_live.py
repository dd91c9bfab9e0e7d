"""``afrg calibrate --live --cell NAME``: calibrate a running cell in one command (thin Zenoh adapter).

1. ask the cell's estimator which model it runs (the base, unless ``--model``);
2. start the dataset recorder (:func:`afrg_estimator.record.run_record`) on the cell, for this job;
3. once audio and F/T force reach it, submit the ``calibrate`` job (ramped and stepped passes over
   1-7 N, ``--duration`` in contact; ``afrg_controller.jobs``) and wait for it to end ``done``;
4. calibrate the base model on the recording (:func:`afrg_estimator.calibrate.calibrate_file`);
5. hot-swap the running estimator to the calibrated model (:func:`afrg_estimator.swap.request_swap`).

Nothing restarts. The labels are the F/T force, whatever feedback the controller runs; F/T feedback
(``afrg controller --feedback ft``) makes the job reach its set points, and a top force of 7 N
needs ``controller.force_limit_n`` above 7.3 N. A refused recording (too short, range not
covered) or a refused swap leaves the running model as it was.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from afrg_shared.config import ConfigError, RuntimeSettings, section

from .calibrate import CalibrateSettings, calibrate_file, format_record
from .record import RecordConfig, RecordSettings, run_record


class LiveCalibrationError(RuntimeError):
    """A step of the live calibration failed; the message names it (the running model is unchanged)."""


@dataclass(frozen=True)
class LiveCalibrateConfig(RuntimeSettings):
    """``afrg calibrate --live``: the cell, Zenoh, and the ``[calibrate]`` and ``[record]`` sections."""

    calibrate: CalibrateSettings = section(CalibrateSettings)
    record: RecordSettings = section(RecordSettings)


@dataclass(frozen=True)
class LiveOptions:
    out_model: Path
    dataset_dir: Path
    base_model: Path | None = None  # None: the model the cell's estimator runs
    contact_s: float = 60.0
    high_force_n: float = 0.0  # 0: the protocol's top (7 N)
    job_id: str = ""
    timeout_s: float = 900.0


def run_live(config: LiveCalibrateConfig, opts: LiveOptions, log: Callable[[str], None] | None = None) -> dict:
    """Run the calibration job on the cell of ``config``, record it, calibrate, swap; a summary."""
    from afrg_shared.keys import CellKeys
    from afrg_shared.session import open_session

    from .swap import SwapError, request_swap

    log = log or (lambda line: print(f"afrg calibrate: {line}", file=sys.stderr, flush=True))
    keys = CellKeys(config.cell)
    job_id = opts.job_id or f"calibrate-{time.strftime('%Y%m%dT%H%M%S')}"
    started = time.monotonic()
    with open_session(config.zenoh) as session:
        try:
            running = request_swap(session, config.cell, None, timeout_s=10.0, ready_timeout_s=30.0)[0]
        except SwapError as exc:
            raise LiveCalibrationError(f"no estimator to calibrate: {exc}") from None
        base = opts.base_model or (Path(running.model_path) if running.model_path else None)
        if base is None:
            raise LiveCalibrationError(f"the estimator of cell {config.cell!r} did not say which model file it runs; "
                                       "give the base model with --model")
        log(f"cell {config.cell}: the estimator runs model {running.model}; calibrating {base}")

        ready, stop, recorded, failure = threading.Event(), threading.Event(), {}, []
        record_config = RecordConfig(cell=config.cell, zenoh=config.zenoh, time=config.time,
                                     record=dataclasses.replace(config.record, job_id=job_id))

        def record() -> None:
            try:
                recorded.update(run_record(record_config, opts.dataset_dir, log=log, on_ready=ready.set, stop=stop))
            except BaseException as exc:  # reported by the main thread
                failure.append(exc)
                ready.set()

        recorder = threading.Thread(target=record, name="calibrate-recorder")
        recorder.start()
        try:
            final = _run_job(session, keys, opts, job_id, ready, failure, log)
            recorder.join(timeout=120.0)  # it stops by itself once the job has ended and its last pass is written
        finally:
            stop.set()  # a failed step: end the recording (its Zenoh session closes before the process exits)
            recorder.join(timeout=30.0)
        if final.state != "done":
            raise LiveCalibrationError(f"the calibration job did not finish: {final.state}: {final.reason}")
        if failure:
            raise LiveCalibrationError(f"the recorder failed: {failure[0]}")
        if not recorded.get("trials_written"):
            raise LiveCalibrationError(f"the recorder wrote no trial of job {job_id!r} "
                                       f"({recorded.get('stop_reason', 'still running')})")
        log(f"recorded {recorded['trials_written']} pass(es), {recorded['audio_s']:.1f} s of audio into "
            f"{opts.dataset_dir}")
        t0 = time.monotonic()
        path, record_ = calibrate_file(base, opts.dataset_dir, opts.out_model, config.calibrate, progress=True)
        calibrate_s = time.monotonic() - t0
        log(f"wrote {path}: {format_record(record_)}")
        try:
            replies = request_swap(session, config.cell, path)
        except SwapError as exc:
            raise LiveCalibrationError(f"the swap was not answered: {exc}") from None
    refused = [r.reason for r in replies if not r.ok]
    if refused:
        raise LiveCalibrationError("the estimator refused the calibrated model: " + "; ".join(refused))
    log(f"cell {config.cell}: the estimator now runs model {replies[0].model} (was {replies[0].previous})")
    return {"job_id": job_id, "base_model": str(base), "model": str(path), "model_hash": replies[0].model,
            "previous_model_hash": replies[0].previous, "trials": recorded["trials"],
            "calibration": record_, "calibrate_s": calibrate_s, "wall_s": time.monotonic() - started}


def _run_job(session, keys, opts: LiveOptions, job_id: str, ready: threading.Event, failure: list,
             log: Callable[[str], None]):
    """Submit the calibration job once the recorder is ready; its final status (``done`` or not)."""
    from afrg_controller.grind import JobClientError, JobEvents, request_job
    from afrg_shared.messages import JobRequest

    if not ready.wait(60.0) or failure:
        raise LiveCalibrationError(f"the recorder got no audio and F/T force from cell {keys.cell!r} within 60 s"
                                   + (f": {failure[0]}" if failure else " (robot and microphone running?)"))
    events = JobEvents(session, keys)
    try:
        request = JobRequest(seq=0, t=0.0, action="start", job_id=job_id, job="calibrate",
                             target_force_n=opts.high_force_n, duration_s=opts.contact_s)
        status = request_job(session, keys, request, ready_timeout_s=30.0)
        if status.state == "refused":
            raise LiveCalibrationError(f"the controller refused the calibration job: {status.reason}")
        log(f"calibration job {job_id!r} started ({opts.contact_s:g} s in contact)")
        final = events.wait_final(job_id, opts.timeout_s, accepted=True)
    except JobClientError as exc:
        raise LiveCalibrationError(str(exc)) from None
    finally:
        events.close()
    if final is None:
        raise LiveCalibrationError(f"the calibration job {job_id!r} gave no result within {opts.timeout_s:g} s")
    return final


def main(argv: Sequence[str] | None = None) -> int:
    """``afrg calibrate --live`` (the ``--live`` flag already taken off by the caller)."""
    import json

    from afrg_shared.cli import config_from_args, service_parser

    from .dataset import DatasetError
    from .modelfile import ModelFileError

    p = service_parser("afrg calibrate --live", "Calibrate a running cell: run the calibration job (F/T-labelled "
                       "ramped and stepped passes over 1-7 N), record it, calibrate the base model on it and "
                       "hot-swap the cell's estimator to the result; nothing restarts.")
    p.add_argument("--out", required=True, metavar="MODEL", help="calibrated model file to write (the estimator "
                   "reads it at this path: same host or a shared directory)")
    p.add_argument("--model", metavar="BASE", help="base model (default: the model the estimator runs)")
    p.add_argument("--dataset", metavar="DIR", help="where the recording goes (default: MODEL's name + .data)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="time in contact (default 60 s)")
    p.add_argument("--force", type=float, default=0.0, metavar="N", help="top force (default 7 N)")
    p.add_argument("--job-id", default="", help="name of the calibration job")
    p.add_argument("--timeout", type=float, default=900.0, metavar="S", help="give up on the job after S s")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    a = p.parse_args(argv)
    try:
        config = config_from_args(LiveCalibrateConfig, a)
    except ConfigError as exc:
        print(f"afrg calibrate: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out).resolve()
    opts = LiveOptions(out_model=out, dataset_dir=Path(a.dataset) if a.dataset else out.with_suffix(".data"),
                       base_model=Path(a.model) if a.model else None, contact_s=a.duration, high_force_n=a.force,
                       job_id=a.job_id, timeout_s=a.timeout)
    try:
        summary = run_live(config, opts)
    except (LiveCalibrationError, DatasetError, ModelFileError, ValueError) as exc:
        print(f"afrg calibrate: {exc}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"calibrated cell {config.cell}: now model {summary['model_hash']} ({summary['model']}), "
              f"{summary['wall_s']:.0f} s in all")
    return 0


__all__ = ["LiveCalibrateConfig", "LiveOptions", "LiveCalibrationError", "run_live", "main"]
