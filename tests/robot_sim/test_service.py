"""``afrg robot-sim`` over Zenoh: lock-step equals the in-process core; misses and real time."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest

from afrg_robot_sim.cell import Scenario, SimulatedCell
from afrg_robot_sim.cli import load_service_config
from afrg_shared.config import ConfigError, ZenohSettings
from afrg_shared.keys import CellKeys
from afrg_shared.messages import AudioChunk, JointCommand, ProcessTruth, RobotState, Wrench
from afrg_shared.procs import afrg_argv, wait_for
from afrg_shared.session import open_session

N_TICKS = 90


def command_for(tick: int) -> np.ndarray:
    """A deterministic command sequence that moves the disc down into the work and back."""
    down = np.array([0.0, 0.0194, 0.0156, -0.035, 0.0, 0.0])  # ~ -10 mm/s of TCP z at home
    return down * (3.0 if tick < 70 else -1.0) + 0.002 * np.sin(0.1 * tick)


class Peer:
    """A tiny controller stand-in: answers RobotState(tick=i) with JointCommand(tick=i)."""

    def __init__(self, endpoint: str, cell: str = "cell0") -> None:
        self.keys = CellKeys(cell)
        self.session = open_session(ZenohSettings(connect=[endpoint]))
        self.received: dict[str, dict[int, object]] = {"state": {}, "wrench": {}, "truth": {}, "audio": {}}
        self.lock = threading.Lock()
        self.cmd_pub = self.session.declare_publisher(self.keys.robot_command)
        subs = [(self.keys.robot_state, RobotState, "state"), (self.keys.force_measured, Wrench, "wrench"),
                (self.keys.process_truth, ProcessTruth, "truth"), (self.keys.audio_raw, AudioChunk, "audio")]
        self.subs = [self.session.declare_subscriber(key, self._handler(cls, name)) for key, cls, name in subs]

    def _handler(self, cls, name):
        def on_sample(sample):
            msg = cls.decode(sample.payload.to_bytes())
            with self.lock:
                self.received[name][msg.tick] = msg
            if name == "state" and self.answer:
                cmd = JointCommand(seq=msg.tick, t=msg.t, tick=msg.tick, dq_rad_s=command_for(msg.tick))
                self.cmd_pub.put(cmd.encode())
        return on_sample

    answer = True

    def announce(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.health("peer"))

    def stats(self) -> dict | None:
        for reply in self.session.get(self.keys.stats("robot_sim"), timeout=2.0):
            if reply.ok is not None:
                return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        return None

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def peer_factory():
    peers = []

    def make(endpoint):
        peers.append(Peer(endpoint))
        return peers[-1]

    yield make
    for p in peers:
        p.close()


def test_lockstep_over_zenoh_gives_the_in_process_trajectory(processes, endpoint, peer_factory):
    proc = processes.start("robot_sim", afrg_argv(
        "robot-sim", "--listen", endpoint, "--max-ticks", str(N_TICKS),
        "--set", "robot_sim.wait_for_services=[\"peer\"]", "--set", "robot_sim.scenario.seed=9",
        "--set", "robot_sim.scenario.material=\"sus304\"", "--set", "time.lockstep_timeout_s=5.0"))
    peer = peer_factory(endpoint)
    time.sleep(0.3)
    peer.announce()
    assert wait_for(lambda: N_TICKS in peer.received["state"] or not proc.alive(), 60.0), proc.output()
    assert wait_for(lambda: not proc.alive(), 10.0), proc.output()
    assert proc.popen.returncode == 0, proc.output()

    cell = SimulatedCell(Scenario(seed=9, material="sus304"), control_rate_hz=100.0)
    obs = cell.reset()
    for tick in range(N_TICKS + 1):
        remote_state = peer.received["state"][tick]
        assert np.array_equal(remote_state.q_rad, obs.robot_state.q_rad), tick
        assert np.array_equal(remote_state.tcp_pos_m, obs.robot_state.tcp_pos_m)
        assert np.array_equal(peer.received["wrench"][tick].force_n, obs.wrench.force_n), (tick, peer.received["wrench"][tick].force_n, obs.wrench.force_n)
        assert peer.received["truth"][tick].fn_true_n == obs.truth.fn_true_n
        assert np.array_equal(peer.received["truth"][tick].depth_mm, obs.truth.depth_mm)
        assert np.array_equal(peer.received["audio"][tick].samples, obs.audio.samples)
        if tick < N_TICKS:
            obs = cell.step(command_for(tick))
    assert max(t.fn_true_n for t in peer.received["truth"].values()) > 1.0  # it did grind


def test_lockstep_counts_misses_and_holds_the_last_command(processes, endpoint, peer_factory):
    proc = processes.start("robot_sim", afrg_argv(
        "robot-sim", "--listen", endpoint, "--set", "time.lockstep_timeout_s=0.02"))
    peer = peer_factory(endpoint)
    peer.answer = False
    assert wait_for(lambda: len(peer.received["state"]) > 20 or not proc.alive(), 30.0), proc.output()
    stats = peer.stats()
    assert stats is not None and stats["lockstep_misses"] >= 20
    assert stats["ticks"] >= stats["lockstep_misses"] - 1
    q = [s.q_rad for s in peer.received["state"].values()]
    assert np.allclose(q[0], q[-1])  # the held command is the initial zero one
    assert proc.stop() == 0


def test_realtime_mode_steps_at_the_wall_clock_period(processes, endpoint, peer_factory):
    proc = processes.start("robot_sim", afrg_argv(
        "robot-sim", "--listen", endpoint, "--set", "time.mode=\"realtime\"",
        "--set", "time.control_rate_hz=125"))
    peer = peer_factory(endpoint)
    assert wait_for(lambda: len(peer.received["state"]) > 5 or not proc.alive(), 30.0), proc.output()
    n0, t0 = len(peer.received["state"]), time.monotonic()
    time.sleep(1.0)
    n1, t1 = len(peer.received["state"]), time.monotonic()
    rate = (n1 - n0) / (t1 - t0)
    assert 100 < rate < 150
    last = max(peer.received["state"])
    assert abs(peer.received["state"][last].t - time.monotonic()) < 1.0  # wall-clock stamps
    assert proc.stop() == 0


def test_service_config_merges_the_scenario_file_and_rejects_bad_values(tmp_path):
    scenario = tmp_path / "scenario.toml"
    scenario.write_text('material = "sus304"\nambient_noise_db = 92.0\nmic_gain_db = -6.0\nseed = 4\n'
                        '[tool]\nstall_torque_nm = 0.08\n')
    cfg = load_service_config(["--scenario", str(scenario), "--max-ticks", "7"])
    sc = cfg.robot_sim.scenario
    assert (sc.material, sc.seed, sc.tool.stall_torque_nm, cfg.robot_sim.max_ticks) == ("sus304", 4, 0.08, 7)
    assert (sc.microphone.ambient_noise_db, sc.microphone.mic_gain_db) == (92.0, -6.0)
    scenario.write_text("disc_sharpness = 1.5\n")
    with pytest.raises(ConfigError, match="disc_sharpness"):
        load_service_config(["--scenario", str(scenario)])
