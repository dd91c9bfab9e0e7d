"""`afrg calibrate --live`: calibration job, recording, calibration and hot swap on a running simulated cell.

Real processes on loopback: the router, ``afrg robot-sim`` (lock-step), ``afrg audio``, ``afrg
estimator`` (the stack model), ``afrg controller`` (F/T feedback, hard limit 9 N so the 7 N top of
the protocol is allowed) and ``afrg calibrate --live`` as its own process. Nothing is restarted:
the estimator that served the cell before serves it after, with the calibrated model.
"""

from __future__ import annotations

import hashlib
import json
import queue

import pytest

from afrg_estimator.calibrate import CALIBRATION_KEY
from afrg_estimator.modelfile import load_model
from afrg_estimator.swap import request_swap
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate
from afrg_shared.procs import ManagedProcess, afrg_argv, free_port, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session
from afrg_stack.launch import start_router, stop_all, wait_for_services

pytestmark = pytest.mark.timeout(600)

KEYS = CellKeys("cell0")
#: tests/stack/conftest.py's CONTROLLER_SET, plus a hard limit above the protocol's 7 N top, and a stall
#: limit below the deterministic cell's 7 N speed (the tool turns at ~45 % of its free speed there,
#: the default stall_speed_ratio; docs/estimator.md, "Calibration")
CONTROLLER_SET = ("controller.feedback_wait_s=0.2", "controller.safe_height_m=0.01", "controller.force_limit_n=9.0",
                  "controller.stall_speed_ratio=0.35")
CONTACT_S = 25.0  # the protocol at 25 s in contact (60 s by default): a shorter test, the same passes


def _sets(values) -> list[str]:
    return [arg for v in values for arg in ("--set", v)]


def test_live_calibration_records_calibrates_and_swaps_the_running_estimator(tmp_path, stack_model):
    logs = tmp_path / "logs"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [start_router(endpoint, KEYS.cell, logs)]
    session = None
    try:
        for name, argv in (("robot_sim", afrg_argv("robot-sim", "--connect", endpoint)),
                           ("audio", afrg_argv("audio", "--source", "sim", "--connect", endpoint)),
                           ("estimator", afrg_argv("estimator", "--model", str(stack_model), "--connect", endpoint)),
                           ("controller", afrg_argv("controller", "--connect", endpoint, "--feedback", "ft",
                                                    *_sets(CONTROLLER_SET)))):
            procs.append(ManagedProcess(name, argv, log_dir=logs))
        session = open_session(ZenohSettings(connect=[endpoint]))
        wait_for_services(session, KEYS, {"robot_sim", "audio", "estimator", "controller"}, procs, 180.0)
        estimator = procs[3]
        before = request_swap(session, KEYS.cell, None, ready_timeout_s=60.0)[0]
        assert before.model == load_model(stack_model).short_hash and before.model_path == str(stack_model)

        out = tmp_path / "cell0-calibrated.pt"
        live = ManagedProcess("calibrate", afrg_argv("calibrate", "--live", "--connect", endpoint, "--out", str(out),
                                                     "--duration", str(CONTACT_S), "--job-id", "cal-1", "--json",
                                                     "--set", "calibrate.min_contact_s=20"),
                              log_dir=logs)
        procs.append(live)
        assert wait_for(lambda: not live.alive(), 480.0, 0.5), live.output()[-3000:]
        text = live.output()
        assert live.popen.returncode == 0, text[-3000:] + "\n".join(p.output()[-1500:] for p in procs[1:5])
        summary, _ = json.JSONDecoder().raw_decode(text[text.index("\n{\n") + 1:])

        # the recording: one trial per pass of the protocol, 1-7 N covered
        assert len(summary["trials"]) == 8
        record = summary["calibration"]
        assert record["contact_s"] >= 0.9 * CONTACT_S - 8 * 0.5  # each pass loses its contact transient at most
        assert record["force_p1_n"] <= 1.5 and record["force_p99_n"] >= 6.5
        # the model file names its base, its data and its method
        calibrated = load_model(out)
        meta = calibrated.metadata[CALIBRATION_KEY]
        assert meta["base_model_sha256"] == hashlib.sha256(stack_model.read_bytes()).hexdigest()
        assert meta["method"] == "isotonic" and len(meta["data_fingerprint"]) == 64
        assert calibrated.output_map is not None

        # the same estimator process now runs it, and its estimates say so
        assert estimator.alive()
        assert summary["model_hash"] == calibrated.short_hash != before.model
        assert request_swap(session, KEYS.cell, None)[0].model == calibrated.short_hash
        got: queue.SimpleQueue = queue.SimpleQueue()
        sub = session.declare_subscriber(KEYS.force_estimate,
                                         lambda s: got.put(ForceEstimate.decode(s.payload.to_bytes())))
        assert got.get(timeout=30.0).model == calibrated.short_hash  # an idle lock-step cell keeps ticking
        sub.undeclare()
        psd = query_stats(session, KEYS, "estimator", 2.0)["keys"][KEYS.audio_psd]
        assert (psd["invalid"], psd["dropped"]) == (0, 0)
    finally:
        stop_all(procs, session)
