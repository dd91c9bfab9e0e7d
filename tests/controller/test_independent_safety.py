"""The safety channels that need no F/T sensor (issue 17 item 3), in closed loop on the simulator
without F/T, each alone (the others switched off where they would see the fault first): the
arm's own force estimate against feedback that under-reads, and the tool's rotation peak when
the tool stalls. Each retracts within 3 control periods of the first period its condition holds,
and the true force stays below the hard limit. (On the stack, with every channel on:
tests/stack/test_faults_no_ft.py.)"""

from __future__ import annotations

import dataclasses

import numpy as np

from afrg_controller.config import ControllerSettings
from afrg_controller.controller import Controller
from afrg_controller.harness import ClosedLoop
from afrg_shared.messages import JobRequest
from afrg_shared.spectrum import peak_frequency, peak_to_floor

RATE_HZ = 100.0


def _cell(**scenario):
    from afrg_robot_sim.cell import Scenario, SimulatedCell
    from afrg_robot_sim.ft_sensor import FtSensorSettings

    return SimulatedCell(Scenario(seed=3, ft_sensor=FtSensorSettings(enabled=False), **scenario), RATE_HZ)


def _start(loop: ClosedLoop, target_n: float) -> None:
    loop.run(30, until=lambda _: False)
    reply = loop.request(JobRequest(seq=0, t=0.0, action="start", job_id="j", target_force_n=target_n, duration_s=20.0))
    assert reply.state == "approach", reply.reason


def _first_retract(loop: ClosedLoop) -> int:
    return loop.trace.phase.index("retract")


def test_feedback_that_under_reads_is_caught_by_the_arms_own_estimate_without_ft():
    # an estimator that reads 40 % of the true force (a speed-controlled tool reads ~0) would drive
    # the true force to 4 N / 0.4 = 10 N; nothing measures it but the arm
    controller = Controller(ControllerSettings(feedback="acoustic"), RATE_HZ)
    seen: list[tuple[float, float, float]] = []  # (arm - bias, feedback, true) delivered per tick

    def feedback(obs):
        value = 0.4 * obs.truth.fn_true_n + 0.3  # an in-air reading of 0.3 N, as PSDRegNet's
        seen.append((obs.arm_wrench.normal_force_n, value, obs.truth.fn_true_n))
        return value

    loop = ClosedLoop(controller, _cell(), feedback=feedback)
    _start(loop, 4.0)
    loop.run(3000)
    final = loop.final_status()
    assert final is not None and final.state == "failed"
    assert "arm's TCP force estimate" in final.reason and "arm_disagreement_n 4 N" in final.reason, final.reason
    # seen[k] was delivered before step k (the ClosedLoop delivers tick k's observation, then steps it)
    bias = controller.arm_bias_n
    arm = np.array([a for a, _, _ in seen]) - bias
    fb = np.array([f for _, f, _ in seen])
    phases = loop.trace.phase
    approach = phases.index("approach")
    over = next(k for k in range(approach, len(phases)) if arm[k] - fb[k] > 4.0)
    retract = _first_retract(loop)
    assert over <= retract <= over + 2, (over, retract)
    assert loop.trace.tcp_vel_cmd_m_s[retract][2] > 0 or loop.trace.tcp_vel_cmd_m_s[retract + 1][2] > 0
    true = np.array(loop.trace.fn_true_n)
    assert true[retract] > 2.5  # it was pushing well past what the feedback said
    assert true.max() < controller.settings.force_limit_n


def test_a_stalling_tool_is_caught_by_its_rotation_peak():
    from afrg_audio.config import AudioServiceConfig
    from afrg_audio.stream import AudioBlock, PsdFramer
    from afrg_robot_sim.faults import FaultSettings
    from afrg_shared.config import load_config

    # the feedback is the true force (a perfect estimator), the arm check off: only the rotation
    # tells that the tool is being braked towards its stall
    settings = dataclasses.replace(ControllerSettings(feedback="acoustic"), arm_disagreement_n=0.0)
    controller = Controller(settings, RATE_HZ)
    framer = PsdFramer(load_config(AudioServiceConfig, overrides=[f"time.control_rate_hz={RATE_HZ}"], env={}).psd_stream(),
                       "lockstep")
    frames: list[tuple[float, float]] = []  # (peak Hz, peak/floor) delivered before each step

    def feedback(obs):
        c = obs.audio
        for frame in framer.process(AudioBlock(start_sample=c.start_sample, samples=c.samples,
                                               sample_rate_hz=c.sample_rate_hz, t=c.t, tick=c.tick)):
            controller.update_psd(obs.t, frame.psd, frame.f_start_hz, frame.df_hz, frame.clipped_fraction)
            frames.append((peak_frequency(frame.psd, frame.f_start_hz, frame.df_hz), peak_to_floor(frame.psd)))
        return obs.truth.fn_true_n

    loop = ClosedLoop(controller, _cell(faults=FaultSettings(kinds=["stall"], after_contact_s=1.0, duration_s=3.0)),
                      feedback=feedback)
    _start(loop, 3.0)
    loop.run(3000)
    final = loop.final_status()
    assert final is not None and final.state == "failed"
    assert "the tool turns at" in final.reason and "stall_speed_ratio 0.45" in final.reason, final.reason
    threshold = settings.stall_speed_ratio * settings.tool_free_speed_hz
    below = next(k for k, (hz, dominance) in enumerate(frames)
                 if hz < threshold and dominance >= settings.stall_min_peak_to_floor)
    retract = _first_retract(loop)
    assert below <= retract <= below + 2, (below, retract)
    assert loop.trace.phase[below - 1] == "grind"  # caught in the grind, not at the contact
    assert max(loop.trace.fn_true_n) < settings.force_limit_n
