"""One realistic instance of every message type, at the size it has in a running cell.

Used by the transport benchmark and by tests that must exercise every stream.
"""

from __future__ import annotations

import numpy as np

from .messages import (ArmWrench, AudioChunk, DiscState, ForceEstimate, FreeSpeed, JobRequest, JobStatus, JointCommand, Message,
                       ModelSwap, ProcessTruth, PsdFrame, RobotState, Wrench)


def example_messages(seed: int = 0) -> list[Message]:
    rng = np.random.default_rng(seed)
    t = 12.34
    return [
        # 100 Hz control at 96 kHz: 960 samples per tick
        AudioChunk(seq=1, t=t, sample_rate_hz=96_000, start_sample=1_184_640,
                   samples=(rng.standard_normal(960) * 0.1).clip(-1, 1).astype("<f4")),
        PsdFrame(seq=2, t=t, tick=1234, f_start_hz=250.0, df_hz=10.0,
                 psd=rng.random(35).astype("<f4"), gap=False),
        ForceEstimate(seq=3, t=t, tick=1234, force_n=3.02, estimator="psdregnet", valid=True, frame_seq=2,
                      confidence=0.93, confidence_reason="", model="a9cc076c1f2e"),
        ModelSwap(seq=3, t=t, model_path="/var/lib/afrg/models/cell0-calibrated.pt", ok=True, model="5d41402abc4b",
                  previous="a9cc076c1f2e"),
        FreeSpeed(seq=3, t=t, hz=577.7, uncertainty_hz=0.05, windows=5, applied=True),
        DiscState(seq=3, t=t, tick=1234, life_used=0.42, sharpness=0.6, mu_predicted=0.47, mu_new=0.59,
                  friction_work_j=2100.0, replace=False, material="sus304", spectral_windows=12),
        Wrench(seq=4, t=t, tick=1234, force_n=np.array([0.1, -0.2, 3.0]), torque_nm=np.array([0.01, 0.0, -0.02]),
               normal_force_n=3.0),
        ArmWrench(seq=4, t=t, tick=1234, force_n=np.array([0.8, -1.9, 4.1]), torque_nm=np.array([0.3, -0.1, 0.2]),
                  normal_force_n=4.1, source="robot_sim"),
        RobotState(seq=5, t=t, tick=1234, q_rad=rng.uniform(-3, 3, 6), dq_rad_s=rng.uniform(-0.1, 0.1, 6),
                   tcp_pos_m=np.array([0.4, 0.1, 0.2]), tcp_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0])),
        JointCommand(seq=6, t=t, tick=1234, dq_rad_s=rng.uniform(-0.1, 0.1, 6)),
        # 100 mm edge at 0.05 mm resolution
        ProcessTruth(seq=7, t=t, tick=1234, tool_speed_rad_s=2900.0, mu=0.5, sharpness=0.9, fn_true_n=3.0,
                     ft_true_n=1.5, in_contact=True, removed_volume_mm3=1.2, depth_x0_m=-0.05,
                     depth_dx_m=5e-5, depth_mm=(rng.random(2000) * 0.5).astype("<f4")),
        JobRequest(seq=8, t=t, action="start", job_id="job-1", job="line", target_force_n=3.0,
                   duration_s=30.0, feed_rate_m_s=0.002, length_m=0.06),
        JobStatus(seq=9, t=t, job_id="job-1", state="grind", progress=0.4,
                  metrics={"steady_state_error_n": 0.03, "force_std_n": 0.05}),
    ]
