"""Scale-out: two `afrg estimator` processes of one group split the cells between them over Zenoh
(liveliness, rendezvous hashing); one is killed and the other takes its cells over, each moved
cell starting from an empty stack (invalid estimates, so its controller retracts, until 40 new
frames are in)."""

from __future__ import annotations

import queue
import signal

import numpy as np

from afrg_estimator.batching import CellAssignment, CellEstimators
from afrg_estimator.modelfile import load_model
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys, cell_of, cell_pattern, cells_key
from afrg_shared.messages import ForceEstimate, PsdFrame
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

CELLS = [f"so{i}" for i in range(8)]


def test_rendezvous_assignment_moves_only_the_lost_members_cells():
    cells = [f"c{i}" for i in range(200)]
    three, two = CellAssignment("a"), CellAssignment("b")
    three.set_members({"a", "b", "c"})
    two.set_members({"a", "b"})
    before = {c: three.owner(c) for c in cells}
    after = {c: two.owner(c) for c in cells}
    assert all(after[c] == before[c] for c in cells if before[c] != "c")  # only c's cells move
    assert 40 < sum(o == "a" for o in before.values()) < 90  # and the cells spread
    assert CellAssignment(None).owns("x")  # no group: every cell


def _frames(n):
    rng = np.random.default_rng(7)
    psd = 0.02 * rng.random((n, 35))
    psd[np.arange(n), rng.integers(6, 29, n)] = 1.0
    return psd.astype(np.float32)


def test_two_estimators_split_the_cells_and_one_takes_over_when_the_other_is_killed(
        processes, endpoint, random_model_file):
    owners = CellAssignment("m1")
    owners.set_members({"m1", "m2"})
    mine = {m: {c for c in CELLS if owners.owner(c) == m} for m in ("m1", "m2")}
    assert mine["m1"] and mine["m2"]  # the names split these cells
    router = processes.start("router", afrg_argv("router", "--listen", endpoint))
    assert wait_for(lambda: "router listening" in router.output(), 30.0), router.output()
    procs = {m: processes.start(f"estimator-{m}", afrg_argv(
        "estimator", "--model", str(random_model_file), "--cells", "so*", "--cell", f"home{m}", "--connect",
        endpoint, "--set", 'estimator.group="g"', "--set", f'estimator.member="{m}"')) for m in ("m1", "m2")}
    session = open_session(ZenohSettings(connect=[endpoint]))
    try:
        def group(m):
            return (query_stats(session, CellKeys(f"home{m}"), "estimator", 0.5) or {}).get("group", {})

        for m in procs:
            assert wait_for(lambda: group(m).get("members") == ["m1", "m2"], 30.0, 0.2), procs[m].output()
        got = {c: queue.SimpleQueue() for c in CELLS}
        sub = session.declare_subscriber(
            cells_key(cell_pattern("so*"), CellKeys("x").force_estimate),
            lambda s: got[cell_of(str(s.key_expr))].put(ForceEstimate.decode(s.payload.to_bytes())))
        pubs = {c: session.declare_publisher(CellKeys(c).audio_psd) for c in CELLS}
        psd = _frames(200)
        sent = {c: [] for c in CELLS}
        answers = {c: [] for c in CELLS}

        def tick(i):  # lock-step: every cell's answer before the next tick
            for c in CELLS:
                frame = PsdFrame(seq=i, t=i / 100, tick=i, f_start_hz=250.0, df_hz=10.0, psd=psd[i])
                sent[c].append(frame)
                pubs[c].put(frame.encode())
            for c in CELLS:
                answers[c].append(got[c].get(timeout=10.0))

        for i in range(60):
            tick(i)
        served = {m: set((query_stats(session, CellKeys(f"home{m}"), "estimator", 2.0) or {})["cells"])
                  for m in procs}
        assert served == mine  # each cell served by its owner alone
        procs["m1"].send_signal(signal.SIGKILL)
        assert wait_for(lambda: group("m2").get("members") == ["m2"], 30.0, 0.1), procs["m2"].output()
        for i in range(60, 110):
            tick(i)
        assert set(query_stats(session, CellKeys("homem2"), "estimator", 2.0)["cells"]) == set(CELLS)
        model = load_model(random_model_file)
        for c in CELLS:
            assert got[c].empty()  # one answer per frame: never two estimators on one cell
            alone = CellEstimators.from_bundle("psdregnet", model, 0.5)
            if c in mine["m2"]:  # never moved: what its frames alone give, all along
                assert answers[c] == [alone.estimate([(c, f)])[0].estimate for f in sent[c]]
            else:  # moved: a fresh stack on m2 from tick 60, invalid until it is full again
                after = answers[c][60:]
                assert [a.valid for a in after] == [False] * 39 + [True] * 11
                assert {a.confidence_reason for a in after[:39]} == {"frame stack filling"}
                assert after == [alone.estimate([(c, f)])[0].estimate for f in sent[c][60:]]
        sub.undeclare()
    finally:
        session.close()
    assert procs["m2"].stop() == 0
