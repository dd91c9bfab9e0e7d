"""The multi-cell batching core (no Zenoh): one forward pass per batch, each cell's estimates bit
for bit those of its frames alone, and the batcher's closing rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from afrg_estimator.batching import BAND_REASON, CellEstimators, FrameBatcher
from afrg_estimator.core import PsdRegNetEstimator
from afrg_estimator.model import FusedPSDRegNet, PSDRegNet
from afrg_estimator.modelfile import load_model
from afrg_shared.messages import PsdFrame


def _frame(psd, tick, *, gap=False, f_start_hz=250.0):
    return PsdFrame(seq=tick, t=tick / 100, tick=tick, f_start_hz=f_start_hz, df_hz=10.0, psd=psd, gap=gap)


def _cell_frames(seed: int, n: int) -> list[PsdFrame]:
    """Confident frames with a gap, a tick jump and a frame of another band in them."""
    rng = np.random.default_rng(seed)
    psd = 0.02 * rng.random((n, 35)).astype(np.float32)
    psd[np.arange(n), rng.integers(6, 29, n)] = 1.0
    frames, tick = [], 1000 * seed
    for i in range(n):
        tick += 7 if i == 100 else 1  # a jump: the stack starts over
        frames.append(_frame(psd[i], tick, gap=(i == 45), f_start_hz=300.0 if i == 145 else 250.0))
    return frames


def test_the_fused_network_gives_each_sample_what_it_gives_alone():
    torch.manual_seed(3)
    net = FusedPSDRegNet(PSDRegNet().eval())
    x = torch.rand(64, 1, 35, 40)
    with torch.inference_mode():
        alone = torch.cat([net(x[i : i + 1]) for i in range(64)])
        differ = [b for b in (2, 3, 5, 8, 13, 16, 31, 32, 64) if not torch.equal(net(x[:b]), alone[:b])]
    assert differ == []


def test_many_cells_in_batches_get_bit_for_bit_the_estimates_of_each_cell_alone(random_model_file):
    bundle = load_model(random_model_file)
    cells = {f"c{k}": _cell_frames(k + 1, 200) for k in range(5)}
    # the stream as one estimator host sees it: cells interleaved, batches of 1 to 9 frames,
    # some holding two frames of one cell
    rng = np.random.default_rng(0)
    stream = [(c, frames[i]) for i in range(200) for c, frames in cells.items() if (c, i) != ("c3", 30)]
    many = CellEstimators.from_bundle("psdregnet", bundle, 0.5)
    got: dict[str, list] = {c: [] for c in cells}
    i = 0
    while i < len(stream):
        size = int(rng.integers(1, 10))
        for out in many.estimate(stream[i : i + size]):
            got[out.cell].append(out.estimate)
        i += size
    assert many.forward_passes < many.batched_frames / 3  # batched, not frame by frame
    for cell in cells:
        sent = [f for c, f in stream if c == cell]
        one = CellEstimators.from_bundle("psdregnet", bundle, 0.5)  # the single-cell service: batches of one
        alone = [one.estimate([(cell, f)])[0].estimate for f in sent]
        assert got[cell] == alone  # every field: seq, tick, force_n, valid, confidence, reason
        core = PsdRegNetEstimator(bundle)  # the in-process path
        for f, est in zip(sent, got[cell]):
            if f.f_start_hz != 250.0:
                assert (est.valid, est.confidence, est.confidence_reason) == (False, 0.0, BAND_REASON)
                core.reset()
            else:
                ref = core.step(f.psd, f.gap, f.tick)
                assert (est.force_n, est.valid, est.confidence, est.confidence_reason) == \
                    (ref.force_n, ref.valid, ref.confidence, ref.reason)
        assert sum(e.valid for e in got[cell]) >= 35


def test_an_unusable_frame_resets_its_own_cell_only(random_model_file):
    many = CellEstimators.from_bundle("psdregnet", load_model(random_model_file), 0.0)
    frames = _cell_frames(1, 45)
    for f in frames[:41]:
        many.estimate([("a", f), ("b", f)])
    bad = PsdFrame(seq=1, t=0.0, tick=frames[41].tick, f_start_hz=250.0, df_hz=10.0, psd=frames[41].psd[:30])
    a, b = many.estimate([("a", bad), ("b", frames[41])])
    assert a.problem and "n_bins: frame=30 model=35" in a.problem and not a.estimate.valid
    assert b.problem == "" and b.estimate.valid
    assert many.cells["a"].unusable == 1 and many.cells["b"].unusable == 0


def test_the_baseline_runs_per_cell_too(random_model_file):
    many = CellEstimators.from_bundle("baseline", load_model(random_model_file), 0.5)
    psd = np.exp(-0.5 * ((np.arange(35) - 15.0) / 1.2) ** 2).astype(np.float32)  # 400 Hz peak
    outs = many.estimate([("a", _frame(psd, 1)), ("b", _frame(psd, 1))])
    assert [o.estimate.estimator for o in outs] == ["baseline", "baseline"]
    assert all(o.estimate.valid for o in outs) and many.forward_passes == 0


class _Recorder:
    def __init__(self):
        self.outcomes = []

    def __call__(self, outcome):
        self.outcomes.append(outcome)


def test_the_batcher_waits_for_expected_cells_until_the_deadline_then_not_again(random_model_file):
    many = CellEstimators.from_bundle("psdregnet", load_model(random_model_file), 0.5)
    rec = _Recorder()
    batcher = FrameBatcher(many, rec, deadline_s=0.05, max_batch=3)
    psd = _cell_frames(1, 1)[0].psd
    batcher.put("a", _frame(psd, 1))
    assert batcher.run_once(5.0) == 1 and batcher.stats.closed_complete == 1  # one cell: no wait
    batcher.put("b", _frame(psd, 1))
    batcher.put("a", _frame(psd, 2))
    assert batcher.run_once(5.0) == 2 and batcher.stats.closed_complete == 2  # both there
    batcher.put("b", _frame(psd, 2))  # a is late
    assert batcher.run_once(5.0) == 1
    assert (batcher.stats.closed_deadline, batcher.stats.late_cells, batcher.expected) == (1, 1, {"b"})
    batcher.put("b", _frame(psd, 3))  # a is not waited for again ...
    assert batcher.run_once(5.0) == 1 and batcher.stats.closed_complete == 3
    batcher.put("a", _frame(psd, 3))  # ... until its next frame
    batcher.put("b", _frame(psd, 4))
    assert batcher.run_once(5.0) == 2 and batcher.expected == {"a", "b"}
    batcher.put("a", _frame(psd, 4))
    batcher.vanish("a")  # gone: not waited for, its stack and queued frame forgotten
    batcher.put("b", _frame(psd, 5))
    assert batcher.run_once(5.0) == 1 and batcher.stats.closed_deadline == 1 and "a" not in many.cells
    batcher.put("a", _frame(psd, 9))
    for tick in (6, 7, 8):
        batcher.put("b", _frame(psd, tick))
    assert batcher.run_once(5.0) == 3 and batcher.stats.closed_full == 1  # max_batch frames
    assert batcher.run_once(5.0) == 1
    assert [(o.cell, o.estimate.tick) for o in rec.outcomes][-4:] == [("a", 9), ("b", 6), ("b", 7), ("b", 8)]
    assert many.cells["a"].seq == 1  # a came back afresh
    assert batcher.run_once(0.0) == 0 and batcher.stats.frames == 12


@pytest.mark.parametrize("bad", [dict(deadline_s=-1.0), dict(deadline_s=0.0, max_batch=0)])
def test_the_batcher_refuses_a_negative_deadline_or_an_empty_batch(random_model_file, bad):
    many = CellEstimators.from_bundle("baseline", load_model(random_model_file), 0.5)
    with pytest.raises(ValueError):
        FrameBatcher(many, _Recorder(), **bad)


def test_a_network_output_that_is_not_a_force_is_an_invalid_estimate(random_model_file):
    many = CellEstimators.from_bundle("psdregnet", load_model(random_model_file), 0.0)
    st = many.state("a")
    st.estimator._forward = lambda x: torch.full((x.shape[0],), float("nan"))  # a broken network
    outs = [many.estimate([("a", f)])[0] for f in _cell_frames(1, 41)]
    last = outs[-1].estimate
    assert not last.valid and "is not a force" in last.confidence_reason and last.force_n == 0.0


def test_a_failing_batch_is_reported_and_the_batcher_serves_the_next_one(random_model_file):
    many = CellEstimators.from_bundle("psdregnet", load_model(random_model_file), 0.5)
    failures, published = [], []

    def publish(outcome):
        if outcome.estimate.tick == 2:
            raise RuntimeError("publisher gone")
        published.append((outcome.cell, outcome.estimate.tick))

    batcher = FrameBatcher(many, publish, deadline_s=0.0, on_failure=lambda items, exc: failures.append(
        ([(c, f.tick) for c, f in items], str(exc))))
    psd = _cell_frames(1, 1)[0].psd
    original = many.estimate
    many.estimate = lambda items: (_ for _ in ()).throw(ValueError("torch broke"))  # the whole batch fails
    batcher.put("a", _frame(psd, 1))
    assert batcher.run_once(5.0) == 1
    many.estimate = original
    for tick in (2, 3):
        batcher.put("a", _frame(psd, tick))
        assert batcher.run_once(5.0) == 1
    assert failures == [([("a", 1)], "torch broke"), ([("a", 2)], "publisher gone")]
    assert published == [("a", 3)]  # the thread went on
