"""The telemetry bridge records the cell's streams into a rerun file that holds what was sent."""

from __future__ import annotations

import dataclasses
from collections import Counter

import pytest
import rerun.chunk as rc

from afrg_shared.config import ZenohSettings
from afrg_shared.examples import example_messages
from afrg_shared.keys import CellKeys
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

KEYS = CellKeys()
KEY_OF = {"audio_chunk": KEYS.audio_raw, "psd_frame": KEYS.audio_psd, "force_estimate": KEYS.force_estimate,
          "wrench": KEYS.force_measured, "robot_state": KEYS.robot_state, "joint_command": KEYS.robot_command,
          "process_truth": KEYS.process_truth, "job_status": KEYS.job_events, "job_request": KEYS.root + "/job/log"}


def rows_per_entity(path) -> Counter:
    rows: Counter = Counter()
    for chunk in rc.RrdReader(path).stream():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


@pytest.fixture
def recording(processes, endpoint, tmp_path):
    out = tmp_path / "run.rrd"
    proc = processes.start("telemetry", afrg_argv("telemetry", "--listen", endpoint, "--save", str(out)))
    session = open_session(ZenohSettings(connect=[endpoint]))
    yield proc, session, out
    session.close()


def test_recording_holds_every_stream_the_cell_published(recording):
    proc, session, out = recording
    assert wait_for(lambda: query_stats(session, KEYS, "telemetry", 0.5) is not None, 30.0), proc.output()
    ticks = 40
    for tick in range(ticks):
        for msg in example_messages():
            fields = {"t": tick * 0.01}
            if hasattr(msg, "tick"):
                fields["tick"] = tick
            session.put(KEY_OF[msg.KIND], dataclasses.replace(msg, **fields).encode())
    session.put(KEYS.force_measured, b"\x00garbage")
    recorded = 6  # of the 9 kinds: not raw audio, joint commands, job requests
    assert wait_for(lambda: (query_stats(session, KEYS, "telemetry", 0.5) or {}).get("logged") == ticks * recorded,
                    20.0)
    stats = query_stats(session, KEYS, "telemetry")
    assert stats["keys"][KEYS.force_measured]["invalid"] == 1
    assert proc.stop() == 0

    rows = rows_per_entity(out)
    assert rows["/force/measured"] == ticks
    assert rows["/force/estimate"] == ticks
    assert rows["/force/true"] == ticks and rows["/tool/rotation_hz"] == ticks
    assert rows["/job/status"] == ticks
    # heavy entities are throttled to 20 Hz of simulated time: 0.4 s -> about 8 frames
    for heavy in ("/psd/spectrogram", "/depth/profile", "/robot/tcp"):
        assert 4 <= rows[heavy] <= 12, (heavy, rows[heavy])
    assert any(path.startswith("/robot/ur5/visual_geometries/") for path in rows), "UR5 model missing"
    assert rows["/robot/joints"] >= 6 * 4  # six joint transforms per throttled state
