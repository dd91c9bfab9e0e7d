"""Dataset format: recorder round trip, crash safety and resume, gaps, import of WAV + CSV."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from afrg_estimator.dataset import (DatasetError, DatasetRecorder, iter_trials, read_force_csv,
                                    read_trial, trial_files)
from afrg_shared.messages import AudioChunk, RobotState, Wrench

SR = 96_000
HOP = SR // 100


def _record_ticks(writer, n_ticks, rng, *, skip_tick=None):
    """Feed ``n_ticks`` simulated ticks (audio chunk, wrench, robot state) to ``writer``."""
    for tick in range(1, n_ticks + 1):
        t = tick / 100.0
        if tick != skip_tick:
            samples = (0.1 * rng.standard_normal(HOP)).astype(np.float32)
            writer.record(audio=AudioChunk(seq=tick, t=(tick - 1) / 100.0 + 1 / SR, tick=tick, sample_rate_hz=SR,
                                           start_sample=(tick - 1) * HOP, samples=samples))
        fn = 0.02 * tick
        writer.record(wrench=Wrench(seq=tick, t=t, tick=tick, force_n=np.array([0.0, 0.1, fn]),
                                    torque_nm=np.zeros(3), normal_force_n=fn),
                      robot_state=RobotState(seq=tick, t=t, tick=tick, q_rad=np.full(6, 0.1 * tick % 3),
                                             dq_rad_s=np.zeros(6), tcp_pos_m=np.array([0.4, 0.0, 0.2]),
                                             tcp_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0])))


def test_recorded_trial_reads_back_with_audio_force_robot_state_and_metadata(tmp_path):
    rng = np.random.default_rng(0)
    rec = DatasetRecorder(tmp_path / "ds", metadata={"scenario": {"material": "aa6061", "seed": 3}})
    with rec.begin_trial("trial_0000", mode="continuous", target_force_n=4.0, audio_sample_rate_hz=SR,
                         metadata={"settings": {"control_rate_hz": 100.0}}) as w:
        _record_ticks(w, 250, rng)
    trial = read_trial(tmp_path / "ds" / "trial_0000.h5")
    rng = np.random.default_rng(0)
    expected_audio = np.concatenate([(0.1 * rng.standard_normal(HOP)).astype(np.float32) for _ in range(250)])
    np.testing.assert_array_equal(trial.audio, expected_audio)
    assert trial.audio_sample_rate_hz == SR and trial.audio_start_time_s == pytest.approx(1 / SR)
    np.testing.assert_allclose(trial.force_t_s, np.arange(1, 251) / 100.0)
    np.testing.assert_allclose(trial.normal_force_n, 0.02 * np.arange(1, 251))
    assert trial.robot["q_rad"].shape == (250, 6) and trial.robot["tcp_quat_wxyz"].shape == (250, 4)
    assert trial.mode == "continuous" and trial.target_force_n == 4.0
    assert trial.metadata == {"scenario": {"material": "aa6061", "seed": 3}, "settings": {"control_rate_hz": 100.0}}
    assert trial.audio_gaps.shape == (0, 2)


def test_storage_is_chunked_and_compressed(tmp_path):
    rec = DatasetRecorder(tmp_path / "ds")
    with rec.begin_trial("t", mode="intermittent", target_force_n=2.0, audio_sample_rate_hz=SR) as w:
        _record_ticks(w, 30, np.random.default_rng(1))
    with h5py.File(tmp_path / "ds" / "t.h5") as f:
        for name in ("trial/audio", "trial/force/normal_n", "trial/robot/q_rad"):
            assert f[name].chunks is not None and f[name].compression == "gzip", name


def test_missing_audio_is_zero_filled_and_recorded_as_a_gap(tmp_path):
    rec = DatasetRecorder(tmp_path / "ds")
    with rec.begin_trial("t", mode="continuous", target_force_n=2.0, audio_sample_rate_hz=SR) as w:
        _record_ticks(w, 20, np.random.default_rng(2), skip_tick=8)
    trial = read_trial(tmp_path / "ds" / "t.h5")
    assert trial.audio.size == 20 * HOP
    assert trial.audio_gaps.tolist() == [[7 * HOP, HOP]]
    assert not np.any(trial.audio[7 * HOP : 8 * HOP])


def test_int16_audio_keeps_the_samples_to_quantisation(tmp_path):
    rec = DatasetRecorder(tmp_path / "ds")
    x = np.sin(np.linspace(0, 200, 5000)).astype(np.float32) * 0.5
    with rec.begin_trial("t", mode="recording", target_force_n=np.nan, audio_sample_rate_hz=SR,
                         audio_dtype="int16") as w:
        w.append_audio(x, start_time_s=0.0)
        w.append_wrench(0.0, 0, 1.0, np.zeros(3), np.zeros(3))
    trial = read_trial(tmp_path / "ds" / "t.h5")
    assert np.max(np.abs(trial.audio - x)) <= 1 / 32768
    with h5py.File(tmp_path / "ds" / "t.h5") as f:
        assert f["trial/audio"].dtype == np.int16


KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from afrg_estimator.dataset import DatasetRecorder
    rec = DatasetRecorder(sys.argv[1])
    for i in range(3):
        name = f"trial_{i:04d}"
        if rec.is_complete(name):
            continue
        w = rec.begin_trial(name, mode="continuous", target_force_n=2.0 + i, audio_sample_rate_hz=96000)
        for k in range(300):
            w.append_audio(np.full(960, 0.01 * i, np.float32), start_time_s=0.0, start_sample=k * 960)
            w.append_wrench(k / 100, k, 0.01 * k, np.zeros(3), np.zeros(3))
            if i == int(sys.argv[2]) and k == 250:
                os.kill(os.getpid(), signal.SIGKILL)  # killed in the middle of a trial
        w.finish()
""")


def test_a_killed_run_keeps_completed_trials_and_a_rerun_resumes(tmp_path):
    script = tmp_path / "collect.py"
    script.write_text(KILLED_RUN)
    ds = tmp_path / "ds"
    first = subprocess.run([sys.executable, str(script), str(ds), "2"], capture_output=True)
    assert first.returncode == -9
    assert [p.name for p in trial_files(ds)] == ["trial_0000.h5", "trial_0001.h5"]
    assert [t.name for t in iter_trials(ds)] == ["trial_0000", "trial_0001"]
    mtimes = {p.name: os.stat(p).st_mtime_ns for p in trial_files(ds)}
    second = subprocess.run([sys.executable, str(script), str(ds), "-1"], capture_output=True)
    assert second.returncode == 0, second.stderr.decode()
    files = trial_files(ds)
    assert [p.name for p in files] == ["trial_0000.h5", "trial_0001.h5", "trial_0002.h5"]
    assert {p.name: os.stat(p).st_mtime_ns for p in files[:2]} == mtimes  # skipped, not rewritten
    assert not list(ds.glob("*.partial"))
    assert read_trial(files[2]).audio.size == 300 * 960


def test_a_complete_trial_is_not_overwritten(tmp_path):
    rec = DatasetRecorder(tmp_path / "ds")
    with rec.begin_trial("t", mode="continuous", target_force_n=2.0, audio_sample_rate_hz=SR) as w:
        _record_ticks(w, 5, np.random.default_rng(3))
    assert rec.is_complete("t")
    with pytest.raises(DatasetError, match="already complete"):
        rec.begin_trial("t", mode="continuous", target_force_n=2.0, audio_sample_rate_hz=SR)


def test_bad_input_is_refused_clearly(tmp_path):
    rec = DatasetRecorder(tmp_path / "ds")
    with pytest.raises(DatasetError, match="mode"):
        rec.begin_trial("t", mode="sideways", target_force_n=2.0, audio_sample_rate_hz=SR)
    w = rec.begin_trial("t", mode="continuous", target_force_n=2.0, audio_sample_rate_hz=SR)
    with pytest.raises(DatasetError, match="start_time_s"):
        w.append_audio(np.zeros(10, np.float32))
    with pytest.raises(DatasetError, match="NaN"):
        w.append_audio(np.array([np.nan], np.float32), start_time_s=0.0)
    w.abort()
    assert not list((tmp_path / "ds").iterdir())


def _write_recording(tmp_path, subtype="PCM_16"):
    import soundfile as sf

    sr = 48_000
    t = np.arange(int(2.5 * sr)) / sr
    audio = 0.4 * np.sin(2 * np.pi * 440 * t)
    wav = tmp_path / "rec.wav"
    sf.write(wav, np.stack([audio, -audio], axis=1), sr, subtype=subtype)
    ft = np.arange(0, 2.5, 0.002)
    csv = tmp_path / "force.csv"
    csv.write_text("timestamp_s,force_n\n" + "".join(f"{a:.4f},{2 + np.sin(a):.5f}\n" for a in ft))
    return wav, csv, audio, ft, 2 + np.sin(ft)


def test_import_of_a_wav_and_force_csv_through_the_cli(tmp_path):
    from afrg_estimator.cli import _run_dataset

    wav, csv, audio, ft, fn = _write_recording(tmp_path)
    out = tmp_path / "real"
    assert _run_dataset(["import", "--wav", str(wav), "--force-csv", str(csv), "--out", str(out),
                         "--audio-start-s", "0.25", "--channel", "1"]) == 0
    (trial,) = list(iter_trials(out))
    assert trial.name == "rec" and trial.mode == "recording"
    assert trial.audio_sample_rate_hz == 48_000 and trial.audio_start_time_s == 0.25
    np.testing.assert_allclose(trial.audio, -audio, atol=1 / 32768 + 1e-6)
    np.testing.assert_allclose(trial.force_t_s, ft, atol=1e-6)
    np.testing.assert_allclose(trial.normal_force_n, fn, atol=1e-5)
    assert trial.metadata["wav"] == "rec.wav" and trial.metadata["channel"] == 1


def test_import_reports_bad_files(tmp_path, capsys):
    from afrg_estimator.cli import _run_dataset

    wav, csv, *_ = _write_recording(tmp_path)
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("timestamp_s,force_n\n0.0,1.0\n0.1,oops\n")
    assert _run_dataset(["import", "--wav", str(wav), "--force-csv", str(bad_csv), "--out", str(tmp_path / "o")]) == 2
    assert "bad.csv:3" in capsys.readouterr().err
    assert _run_dataset(["import", "--wav", str(wav), "--force-csv", str(csv), "--out", str(tmp_path / "o"),
                         "--channel", "5"]) == 2
    assert "channel 5" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="increasing"):
        unordered = tmp_path / "u.csv"
        unordered.write_text("1.0,1\n0.5,2\n")
        read_force_csv(unordered)


def test_collect_without_the_simulator_stack_fails_with_a_clear_error(capsys, monkeypatch):
    import sys

    from afrg_estimator.cli import _run_dataset

    monkeypatch.setitem(sys.modules, "afrg_stack.collect", None)  # as if afrg_stack were not installed
    assert _run_dataset(["collect", "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert "afrg dataset collect" in err and "afrg-stack" in err
