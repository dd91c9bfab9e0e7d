"""Hot swap: a running `afrg estimator` loads another model between two frames, over Zenoh.

Frames stream at 100 Hz while the swap is asked for; every frame gets exactly one estimate, none
goes invalid, the estimates name model A up to one frame and model B from the next, and B's first
estimate is what B gives on the very stack A had built (the stack is kept). A model for another
encoder is refused through `afrg estimator swap` and the running model stays.
"""

from __future__ import annotations

import queue
import subprocess
import threading
import time

import numpy as np
import pytest

from afrg_estimator.core import PsdRegNetEstimator
from afrg_estimator.modelfile import load_model, save_model
from afrg_estimator.model import PSDRegNet
from afrg_estimator.swap import request_swap
from afrg_shared.config import ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import ForceEstimate, PsdFrame
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.runtime import query_stats
from afrg_shared.session import open_session

KEYS = CellKeys("cellswap")
RATE_HZ = 100.0
N_FRAMES = 300
SWAP_AT = 120  # frames published before the swap is asked for


def _frames(n: int) -> np.ndarray:
    """Frames with a dominant in-range peak over a low random floor (confident)."""
    rng = np.random.default_rng(16)
    frames = 0.02 * rng.random((n, 35))
    frames[np.arange(n), rng.integers(6, 29, n)] = 1.0
    return frames.astype(np.float32)


@pytest.fixture
def other_models(tmp_path, encoder_dict):
    """Model B (same encoder, other weights) and model C (another encoder window)."""
    import torch

    torch.manual_seed(2)
    b = save_model(tmp_path / "b.pt", PSDRegNet(), label_mean_n=3.5, label_std_n=1.2, encoder_settings=encoder_dict)
    c = save_model(tmp_path / "c.pt", PSDRegNet(), label_mean_n=3.5, label_std_n=1.2,
                   encoder_settings={**encoder_dict, "window_s": 0.05})
    return b, c


def test_a_swap_at_100_hz_drops_no_frame_and_invalidates_no_estimate(processes, endpoint, random_model_file,
                                                                       other_models):
    model_b, model_c = other_models
    a_hash, b_hash = load_model(random_model_file).short_hash, load_model(model_b).short_hash
    assert a_hash != b_hash and len(a_hash) == 12
    proc = processes.start("estimator", afrg_argv("estimator", "--model", str(random_model_file), "--cell", KEYS.cell,
                                                  "--listen", endpoint))
    session = open_session(ZenohSettings(connect=[endpoint]))
    try:
        assert wait_for(lambda: query_stats(session, KEYS, "estimator", 0.5) is not None, 30.0, 0.2), proc.output()
        got: queue.SimpleQueue = queue.SimpleQueue()
        sub = session.declare_subscriber(KEYS.force_estimate,
                                         lambda s: got.put(ForceEstimate.decode(s.payload.to_bytes())))
        assert request_swap(session, KEYS.cell, None)[0].model == a_hash  # status: the model in use
        pub = session.declare_publisher(KEYS.audio_psd)
        frames = _frames(N_FRAMES)
        replies: list = []
        swap_asked = threading.Event()

        def swap() -> None:
            swap_asked.wait()
            replies.extend(request_swap(session, KEYS.cell, model_b))

        swapper = threading.Thread(target=swap)
        swapper.start()
        start = time.monotonic()
        for k, psd in enumerate(frames):  # 100 Hz pacing of the stream: the load, not a synchronisation
            time.sleep(max(0.0, start + k / RATE_HZ - time.monotonic()))
            tick = 1000 + k
            pub.put(PsdFrame(seq=k + 1, t=tick / RATE_HZ, tick=tick, f_start_hz=250.0, df_hz=10.0, psd=psd).encode())
            if k == SWAP_AT:
                swap_asked.set()
        swapper.join(timeout=30.0)
        out = [got.get(timeout=10.0) for _ in range(N_FRAMES)]
        sub.undeclare()
        assert len(replies) == 1 and replies[0].ok, replies
        assert (replies[0].model, replies[0].previous) == (b_hash, a_hash)

        # every frame answered once, in order; from a full stack on every estimate valid, across the swap
        assert [e.frame_seq for e in out] == list(range(1, N_FRAMES + 1))
        assert all(e.valid for e in out[39:]), [(e.frame_seq, e.confidence_reason) for e in out[39:] if not e.valid]
        models = [e.model for e in out]
        switch = models.index(b_hash)
        assert set(models[:switch]) == {a_hash} and set(models[switch:]) == {b_hash}
        assert SWAP_AT < switch < N_FRAMES - 20, switch  # swapped while frames were streaming
        # B's first estimate is B on the stack A had built: the stack survived the swap
        core_b = PsdRegNetEstimator(load_model(model_b), warmup_runs=0)
        expected = [core_b.step(f) for f in frames[: switch + 1]][-1]
        assert out[switch].force_n == pytest.approx(expected.force_n, rel=1e-5, abs=1e-5)
        stats = query_stats(session, KEYS, "estimator", 2.0)
        psd = stats["keys"][KEYS.audio_psd]
        assert (psd["received"], psd["invalid"], psd["dropped"]) == (N_FRAMES, 0, 0)
        assert stats["model"]["model"] == b_hash and stats["model"]["swaps"] == 1

        # another encoder's model: refused by the CLI with the differing field named, B stays
        cli = subprocess.run(afrg_argv("estimator", "swap", "--model", str(model_c), "--cell", KEYS.cell,
                                       "--connect", endpoint), capture_output=True, text=True, timeout=60)
        assert cli.returncode == 1, cli.stdout + cli.stderr
        assert "window_s" in cli.stderr and f"still running {b_hash}" in cli.stderr
        assert request_swap(session, KEYS.cell, None)[0].model == b_hash
    finally:
        session.close()
