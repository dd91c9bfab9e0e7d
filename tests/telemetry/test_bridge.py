"""The telemetry bridge records the cell's streams into a rerun file that holds what was sent:
each cell under ``/<cell>/``, liveliness as alive/lost, the stats as rates and counters, and time
from the start of the run."""

from __future__ import annotations

import dataclasses
import warnings
from collections import Counter

import msgpack
import numpy as np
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
          "process_truth": KEYS.process_truth, "job_status": KEYS.job_events, "job_request": KEYS.root + "/job/log",
          "free_speed": KEYS.tool_free_speed, "arm_wrench": KEYS.force_arm, "disc_state": KEYS.tool_disc,
          "model_swap": KEYS.estimator_model}  # a swap's query payload: put where a query goes


def chunks(path):
    with warnings.catch_warnings():  # a FileSink's .rrd has no footer: the reader says so
        warnings.simplefilter("ignore")
        return list(rc.RrdReader(path).stream())


def rows_per_entity(path) -> Counter:
    """Rows logged on the timeline per entity; a static-only entity (a style, the scene) counts 0."""
    rows: Counter = Counter()
    for chunk in chunks(path):
        rows[chunk.entity_path] += 0 if chunk.is_static else chunk.num_rows
    return rows


def column(path, entity: str, name: str) -> list[tuple[float, object]]:
    """``(run_time s, value)`` of one component column of ``entity``, in time order."""
    out = []
    for chunk in chunks(path):
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if name not in batch.schema.names:
            continue
        times = batch.column(batch.schema.names.index("run_time")).to_pylist()
        out += [(t.total_seconds(), v) for t, v in zip(times, batch.column(batch.schema.names.index(name)).to_pylist())
                if v is not None]
    return sorted(out, key=lambda tv: tv[0])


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
    recorded = 9  # of the 13 kinds: not raw audio, joint commands, job requests, model swaps
    assert wait_for(lambda: (query_stats(session, KEYS, "telemetry", 0.5) or {}).get("logged") == ticks * recorded,
                    20.0)
    stats = query_stats(session, KEYS, "telemetry")
    assert stats["keys"][KEYS.force_measured]["invalid"] == 1
    assert proc.stop() == 0

    rows = rows_per_entity(out)
    assert rows["/cell0/force/measured"] == ticks
    assert rows["/cell0/force/estimate"] == ticks
    assert rows["/cell0/force/confidence"] == ticks  # the estimate's confidence, its own series
    assert [v for _, v in column(out, "/cell0/force/confidence", "Scalars:scalars")][:1] in ([0.93], [[0.93]])
    assert rows["/cell0/force/true"] == ticks and rows["/cell0/tool/rotation_hz"] == ticks
    assert rows["/cell0/tool/peak_hz"] == ticks and rows["/cell0/tool/free_speed_hz"] == ticks
    assert rows["/cell0/job/phase"] == ticks and rows["/cell0/events"] >= ticks
    assert rows["/cell0/force/arm"] == ticks and rows["/cell0/process/disc_life_used"] == ticks
    # heavy entities are throttled: the pose to 20 Hz of the run, the spectrogram to 5 Hz, the
    # depth profile to 2 Hz: 0.4 s -> about 8, 2 and 1 frames
    assert 4 <= rows["/cell0/robot/tcp"] <= 12, rows["/cell0/robot/tcp"]
    assert 1 <= rows["/cell0/psd/spectrogram"] <= 4 and 1 <= rows["/cell0/depth/surface"] <= 2
    assert any(path.startswith("/cell0/robot/ur5/visual_geometries/") for path in rows), "UR5 model missing"
    assert rows["/cell0/robot/joints"] >= 6 * 4  # six joint transforms per throttled state
    # the depth profile's x-axis is millimetres along the edge, not cell indices
    (_, x_mm), *_ = column(out, "/cell0/depth/surface", "BarChart:abscissa")
    truth = next(m for m in example_messages() if m.KIND == "process_truth")
    expected = (truth.depth_x0_m + truth.depth_dx_m * np.arange(len(truth.depth_mm))) * 1e3
    assert np.allclose(x_mm[0]["buffer"], expected, atol=1e-3)
    assert column(out, "/cell0/health/telemetry/alive", "StateChange:state")[0][1] == ["alive"]


def test_several_cells_each_under_its_own_path_with_liveliness_and_stats(processes, endpoint, tmp_path):
    """``--cells 'cell*'``: two cells, a service of one answers stats, then its token goes (lost)."""
    out = tmp_path / "cells.rrd"
    proc = processes.start("telemetry", afrg_argv("telemetry", "--listen", endpoint, "--save", str(out),
                                                  "--cells", "cell*", "--set", "telemetry.stats_poll_s=0.2"))
    session = open_session(ZenohSettings(connect=[endpoint]))
    try:
        assert wait_for(lambda: query_stats(session, KEYS, "telemetry", 0.5) is not None, 30.0), proc.output()
        a, b = CellKeys("cellA"), CellKeys("cellB")
        counters = {"received": 0, "published": 0, "invalid": 3, "dropped": 1}

        def answer(query) -> None:
            counters["received"] += 100
            query.reply(b.stats("fake"), msgpack.packb({"keys": {b.audio_psd: counters}, "lockstep_misses": 2}))

        token = session.liveliness().declare_token(b.health("fake"))
        queryable = session.declare_queryable(b.stats("fake"), answer)
        wrench = next(m for m in example_messages() if m.KIND == "wrench")
        for tick in range(20):
            for keys, force in ((a, 1.0), (b, 2.0), (CellKeys("other"), 9.0)):
                session.put(keys.force_measured,
                            dataclasses.replace(wrench, t=tick * 0.01, tick=tick, normal_force_n=force).encode())
        assert wait_for(lambda: counters["received"] >= 300, 20.0), proc.output()
        token.undeclare()
        queryable.undeclare()
        assert wait_for(lambda: query_stats(session, KEYS, "telemetry", 0.5).get("logged") == 40, 20.0)
        assert query_stats(session, KEYS, "telemetry")["cells"] == ["cell0", "cellA", "cellB"]
        time_of_loss = 0.19  # the cell's latest run time when the token went
    finally:
        session.close()
    assert proc.stop() == 0

    rows = rows_per_entity(out)
    assert rows["/cellA/force/measured"] == 20 and rows["/cellB/force/measured"] == 20
    assert not any(path.startswith("/other/") for path in rows)
    assert {v[0] for _, v in column(out, "/cellB/force/measured", "Scalars:scalars")} == {2.0}
    states = column(out, "/cellB/health/fake/alive", "StateChange:state")
    assert [s for _, s in states][:1] == [["alive"]] and states[-1][1] == ["lost"], states
    assert states[-1][0] == pytest.approx(time_of_loss, abs=1e-6)
    assert [v for _, v in column(out, "/cellB/health/fake/alive", "Scalars:scalars")][-1] == [0.0]
    assert column(out, "/cellB/health/fake/invalid", "Scalars:scalars")[-1][1] == [3.0]
    assert column(out, "/cellB/health/fake/dropped", "Scalars:scalars")[-1][1] == [1.0]
    assert column(out, "/cellB/health/fake/lockstep_misses", "Scalars:scalars")[-1][1] == [2.0]
    rates = [v[0] for _, v in column(out, "/cellB/rates/fake", "Scalars:scalars")]
    assert rates and all(r > 0 for r in rates), rates
    table = column(out, "/cellB/health/table", "TextDocument:text")[-1][1]
    table = table[0] if isinstance(table, list) else table
    assert "fake | **LOST**" in table and "1 service(s) lost: fake" in table, table
    events = [e[0] if isinstance(e, list) else e for _, e in column(out, "/cellB/events", "TextLog:text")]
    assert "service fake LOST" in events and any("3 more invalid" in e for e in events), events
