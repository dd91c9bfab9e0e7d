"""`afrg estimator --cells 'mc*'` in its own process over real Zenoh on loopback: one estimator for
many cells, each cell's estimates those of its frames alone whatever the other cells send."""

from __future__ import annotations

import queue

import numpy as np

from afrg_estimator.batching import CellEstimators
from afrg_estimator.modelfile import load_model
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys, cell_of, cell_pattern, cells_key
from afrg_shared.messages import ForceEstimate, PsdFrame
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

HOME = CellKeys("home0")
CELLS = ("mcA", "mcB")


def _frames(seed, n):
    rng = np.random.default_rng(seed)
    frames = 0.02 * rng.random((n, 35))
    frames[np.arange(n), rng.integers(6, 29, n)] = 1.0
    return frames.astype(np.float32)


def _alive(session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5))


def test_one_estimator_serves_many_cells_and_one_cells_bad_or_late_frames_touch_no_other(
        processes, endpoint, random_model_file):
    # a deadline of 100 ms (the most allowed), not the default 2.5 ms: B's frame, sent right after
    # A's, then joins A's batch on any but a stalled machine; only A's silence closes one on it
    proc = processes.start("estimator-cells", afrg_argv(
        "estimator", "--model", str(random_model_file), "--cells", "mc*", "--cell", HOME.cell, "--listen", endpoint,
        "--set", "estimator.batch_deadline_periods=10"))
    session = open_session(ZenohSettings(connect=[endpoint]))
    try:
        assert wait_for(lambda: query_stats(session, HOME, "estimator", 0.5) is not None, 30.0, 0.2), proc.output()
        got = {c: queue.SimpleQueue() for c in CELLS}
        sub = session.declare_subscriber(
            cells_key(cell_pattern("mc*"), HOME.force_estimate),
            lambda s: got[cell_of(str(s.key_expr))].put(ForceEstimate.decode(s.payload.to_bytes())))
        pubs = {c: session.declare_publisher(CellKeys(c).audio_psd) for c in CELLS}
        psd = {c: _frames(i, 140) for i, c in enumerate(CELLS)}
        sent: dict[str, list[PsdFrame]] = {c: [] for c in CELLS}

        def send(cell, i, tick, f_start_hz=250.0):
            frame = PsdFrame(seq=i, t=tick / 100, tick=tick, f_start_hz=f_start_hz, df_hz=10.0, psd=psd[cell][i])
            sent[cell].append(frame)
            pubs[cell].put(frame.encode())

        answers = {c: [] for c in CELLS}
        for i in range(140):
            a_sends = not 50 <= i < 60  # A is silent (late) for 10 ticks; it comes back with a tick jump
            if i == 20:
                pubs["mcA"].put(b"\x93garbage")
            if i == 35:  # a message of another kind on A's PSD key
                pubs["mcA"].put(ForceEstimate(seq=1, t=0.0, tick=1, force_n=1.0, estimator="x", valid=True).encode())
            if a_sends:
                send("mcA", i, 1000 + i, f_start_hz=300.0 if i == 45 else 250.0)
            send("mcB", i, 5000 + i)
            for cell in CELLS if a_sends else ("mcB",):  # lock-step: every answer before the next tick
                answers[cell].append(got[cell].get(timeout=10.0))

        model = load_model(random_model_file)
        for cell in CELLS:  # what the single-cell path gives each cell's frames alone, bit for bit
            alone = CellEstimators.from_bundle("psdregnet", model, 0.5)
            assert answers[cell] == [alone.estimate([(cell, f)])[0].estimate for f in sent[cell]]
            assert sum(a.valid for a in answers[cell]) >= 20
        assert answers["mcA"][45].confidence_reason == "frame band differs from the model's"

        def stats(cell):
            return query_stats(session, CellKeys(cell), "estimator", 0.5) or {}

        # every bad input counted once, on its own cell
        assert wait_for(lambda: stats("mcA").get("keys", {}).get(CellKeys("mcA").audio_psd, {}).get("invalid") == 3,
                        10.0, 0.2)
        b = stats("mcB")
        assert b["cell"] == "mcB" and b["keys"][CellKeys("mcB").audio_psd] == \
            {"received": 140, "published": 0, "invalid": 0, "dropped": 0}
        assert b["cells"]["mcA"] == {"estimates": 130, "valid": sum(a.valid for a in answers["mcA"]), "unusable": 1}
        # A's silence closed a batch on the deadline; every tick's pair went together, but maybe the
        # first (B is not expected before its first frame): at most 2 + 129 pairs + 10 of B alone
        batching = b["batching"]
        assert batching["closed_deadline"] >= 1 and batching["frames"] == 270 and batching["batches"] <= 141
        assert got["mcA"].empty() and got["mcB"].empty()  # nothing answered twice, garbage unanswered

        # a cell appears and vanishes with its audio service's token, no restart
        key = CellKeys("mcC").health("estimator")
        assert not _alive(session, key)
        token = session.liveliness().declare_token(CellKeys("mcC").health("audio"))
        assert wait_for(lambda: _alive(session, key), 10.0, 0.1)
        assert stats("mcC")["cell"] == "mcC"
        token.undeclare()
        assert wait_for(lambda: not _alive(session, key), 10.0, 0.1)
        assert _alive(session, CellKeys("mcA").health("estimator"))  # a cell found by its frames stays
        assert proc.alive()
        sub.undeclare()
    finally:
        session.close()
    assert proc.stop() == 0
