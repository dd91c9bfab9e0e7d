"""``afrg dataset record``: training trials recorded from any running cell over Zenoh.

The recorder joins a cell's Zenoh network as one more service (``recorder``) and listens; it
sends nothing and needs nothing but the keys, so it records the simulated stack and a real cell
(``afrg robot-ur`` + ``afrg audio --publish-raw``) alike:

* ``audio/raw`` (:class:`AudioChunk`), ``force/measured`` (:class:`Wrench`), ``robot/state``
  (:class:`RobotState`) and, when present (simulator), ``process/truth`` (:class:`ProcessTruth`);
* ``job/events`` (:class:`JobStatus`): where the passes of a job begin and end, and the pass's
  set point: the controller puts ``target_force_n`` and ``ramp_s`` in the metrics of every event
  of a job. A pass whose events carry no target gets ``target_force_n = NaN``.

**One trial per pass.** A pass is what the paper's dataset calls a trial: one fixed point in
contact for ``duration_s`` (a ``fixed-point`` job is one pass, a ``trials`` job one pass per point
and repetition, a ``line`` job one pass). The trial runs from the pass's first ``approach``
event (the transit at the safe height included: the job events do not tell it apart) to the next
pass's ``approach`` or the job's final event, so 0 N, the contact transient and the lift-off are
in it. It is written through :class:`~afrg_estimator.dataset.DatasetRecorder` (one HDF5 file per
trial, renamed into place when complete), so a recorder killed mid-trial keeps every completed
trial and loses only the one in progress. A pass is **written only when it ended normally**:
the next pass began or the job ended ``done``; the last pass of a ``failed`` or ``stopped`` job,
and a pass still open when the recorder stops, are discarded and counted. A pass without audio
(no microphone publishing on ``audio/raw``) or without F/T force is skipped with a message: such
a trial cannot train the estimator. A trial's ``mode`` is the paper's: ``"continuous"`` when its
job ramped the target up from contact (``JobRequest.ramp_s`` > 0, ``afrg grind --ramp-s``),
``"intermittent"`` when the target was stepped at contact.

**Time.** Messages are stored with their own ``t`` (simulation time in lock-step, the
publisher's monotonic clock in real time), untouched; the arrival time of every audio chunk and
wrench at the recorder (monotonic and wall clock) goes into the extra logs ``arrival_audio`` and
``arrival_force``, so recordings from hosts with different clocks can be re-aligned later. A
message belongs to a pass by its ``t``: pass boundaries are the controller's event times when a
stream's clock agrees with the controller's within ``record.clock_tolerance_s`` (lock-step; real
time on one host), otherwise that stream's latest ``t`` when the event arrived (a warning says
so; the trial's metadata records which rule each stream used). Data is held ``record.hold_s``
of wall time before it is assigned, so an event that arrives a little after the data it bounds
still cuts in the right place.

**Audio gaps.** ``AudioChunk.start_sample`` must advance by the chunk size; a jump forward is a
gap: zero-filled and listed in the trial's ``audio_gaps`` (the training loader drops every stack
that overlaps one). A gap longer than ``record.max_audio_gap_s``, a jump backwards (the audio
source restarted) or a change of sample rate makes the pass unusable: discarded with the reason.

**Audio-to-F/T offset.** Every trial's metadata holds ``audio_offset``: the lag between the
audio's and the F/T force's events at the pass's first contact and its retract, measured from the
signals (the grinding band's energy against the normal force, :mod:`afrg_estimator.offset`), in
ms with a fit quality per edge and per pass; and ``audio_offset_recording``, the median over the
trials this recording has written so far (the summary's ``audio_offset`` is over all of them).
``lag_ms > 0``: the audio's stamps are late by that much. The stamps are stored unchanged.

Malformed payloads are dropped and counted by :class:`afrg_shared.runtime.Service` (``invalid``),
as are data for a trial already written (``late``) and force samples older than the previous
one (``out_of_order``); the summary prints them all.

The core (:class:`LiveRecorder`) is plain Python without Zenoh; :func:`run_record` is the adapter.
"""

from __future__ import annotations

import collections
import json
import math
import queue
import re
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from afrg_shared.config import ConfigError, RuntimeSettings, section, setting, to_dict

from .offset import EnvelopeBuilder, combine, measure_pass

SERVICE_NAME = "recorder"
STREAMS = ("audio", "force", "robot", "truth")
ENDED = ("done", "failed", "stopped")  # a job that ran and is over ("refused" never ran)
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")


@dataclass(frozen=True)
class RecordSettings:
    """The ``[record]`` section of ``afrg dataset record``."""

    job_id: str = setting("", help="record only this job ('' = every job)")
    jobs: int = setting(0, lo=0, hi=1_000_000, help="stop once this many recorded jobs have ended (0: no limit)")
    max_duration_s: float = setting(0.0, lo=0.0, hi=1e7, help="stop after this much wall-clock time (0: no limit)")
    hold_s: float = setting(0.5, lo=0.0, hi=60.0,
                            help="wall time data is held before it is assigned to a pass (late job events)")
    clock_tolerance_s: float = setting(2.0, lo=0.0, hi=1e6,
                                       help="a stream whose t is this close to the controller's shares its clock")
    max_audio_gap_s: float = setting(1.0, lo=0.0, hi=60.0,
                                     help="a longer hole in the audio discards the pass (shorter: zero-filled)")
    audio_dtype: str = setting("float32", choices=("float32", "int16"), help="int16 halves the size")
    offset_max_lag_s: float = setting(0.1, lo=0.005, hi=1.0,
                                      help="audio-to-F/T lags searched: [-this, this] (afrg_estimator.offset)")
    offset_min_quality: float = setting(0.5, lo=0.0, hi=1.0,
                                        help="an edge's lag is used when its fit R² is at least this")


@dataclass(frozen=True)
class RecordConfig(RuntimeSettings):
    record: RecordSettings = section(RecordSettings)


@dataclass
class RecordCounters:
    """What a recording did; the summary and the ``recorder`` stats show these."""

    trials_written: int = 0
    audio_s: float = 0.0
    skipped_no_audio: int = 0
    skipped_no_force: int = 0
    discarded: int = 0  # passes that did not end normally, or whose audio became unusable
    missed_passes: int = 0  # passes already under way when the recorder joined
    late: int = 0  # data for a trial already written
    out_of_order: int = 0  # force samples older than the previous one of the trial
    audio_gaps: int = 0
    audio_gap_samples: int = 0
    jobs_ended: int = 0


@dataclass
class _Pass:
    job_id: str
    index: int
    label: str
    start: dict[str, float]  # per stream, on that stream's clock
    clock: dict[str, str]  # per stream: "controller" (its t agrees) or "arrival"
    start_t: float  # the controller's time of the pass start
    target_force_n: float = math.nan  # from the job's events (JobStatus.metrics)
    ramp_s: float = 0.0  # likewise; > 0: the paper's continuous mode
    end: dict[str, float] | None = None
    end_t: float = math.nan
    close_arrival: float = math.nan
    outcome: str = ""  # "" while open, then "complete" or the reason it is discarded
    writer: Any = None
    pending: list = field(default_factory=list)  # rows before the first audio (the writer needs its rate)
    next_sample: int | None = None
    sample_rate_hz: int = 0
    last_force_t: float = -math.inf
    force_rows: int = 0
    chunks: int = 0
    audio_source: str = ""
    unusable: str = ""  # why the content cannot be kept (audio restarted, long gap, ...)
    job_result: dict | None = None  # the final JobStatus, for the last pass of a job
    finished: bool = False
    ft_bias: tuple | None = None  # the pass's first force sample (normal, force, torque): the labels' bias
    envelope: Any = None  # the audio's band energy (offset.EnvelopeBuilder), for the audio-to-F/T lag
    force_trace: list = field(default_factory=list)  # (t, biased normal force), likewise

    def contains(self, stream: str, t: float) -> bool:
        return t >= self.start[stream] and (self.end is None or t < self.end[stream])


@dataclass
class _Job:
    job_id: str
    wanted: bool
    state: str = ""
    passes: int = 0
    current: _Pass | None = None
    ended: bool = False


class LiveRecorder:
    """Turns the cell's messages, in arrival order, into trials (no Zenoh here).

    Parameters
    ----------
    dataset:
        The :class:`~afrg_estimator.dataset.DatasetRecorder` trials are written through.
    settings:
        The ``[record]`` section.
    metadata:
        Stored with every trial (cell, host, endpoints, ...).
    log:
        Receives one line per trial written, skipped or discarded, and per warning.

    Feed every message with :meth:`on_status` or :meth:`on_data` together
    with its arrival time, call :meth:`poll` regularly and :meth:`close` at the end.
    """

    def __init__(self, dataset, settings: RecordSettings = RecordSettings(), *,
                 metadata: Mapping[str, Any] | None = None, log: Callable[[str], None] = print) -> None:
        self.dataset = dataset
        self.settings = settings
        self.metadata = dict(metadata or {})
        self.counters = RecordCounters()
        self.written: list[Path] = []
        self._log = log
        self._held: collections.deque = collections.deque()  # (arrival, stream, msg, wall)
        self._latest_t: dict[str, float] = {}
        self._jobs: dict[str, _Job] = {}
        self._passes: list[_Pass] = []  # open or closing, oldest first
        self._done_passes: collections.deque = collections.deque(maxlen=8)  # for late-data detection
        self._names: set[str] = set()
        self._warned: set[str] = set()
        #: the audio-to-F/T lag of every trial written (afrg_estimator.offset.measure_pass)
        self.offsets: list[dict] = []

    # ------------------------------------------------------------------ inputs

    def on_data(self, stream: str, msg, arrival_s: float, wall_s: float) -> None:
        """An :class:`AudioChunk` / :class:`Wrench` / :class:`RobotState` / :class:`ProcessTruth`."""
        if stream not in STREAMS:
            raise ValueError(f"unknown stream {stream!r}; one of {STREAMS}")
        self._latest_t[stream] = msg.t
        self._held.append((arrival_s, stream, msg, wall_s))

    def on_status(self, status, arrival_s: float) -> None:
        """A :class:`JobStatus` from ``job/events``: passes begin and end here."""
        job = self._jobs.get(status.job_id)
        if job is not None and job.ended and status.state == "approach":
            job = None  # the id is used again (a restarted controller counts its job ids from 1 again)
        if status.state == "refused":
            return  # a job that never ran
        if job is None:
            if status.state in ENDED or status.state == "idle":
                return  # a job that ran before the recorder joined
            wanted = not self.settings.job_id or status.job_id == self.settings.job_id
            job = self._jobs[status.job_id] = _Job(status.job_id, wanted)
            if status.state != "approach":  # joined in the middle of a pass: that one is lost
                if wanted:
                    self.counters.missed_passes += 1
                    self._say(f"job {status.job_id!r} was already in {status.state} when the recorder joined: "
                              "its current pass is not recorded")
                job.passes += 1
        if job.ended:
            return
        previous, job.state = job.state, status.state
        if status.state == "approach" and previous != "approach":  # a pass begins (its transit included)
            if job.current is not None:
                self._close(job.current, status.t, arrival_s, "complete")
            job.current = self._open(job, status) if job.wanted else None
            job.passes += 1
        elif status.state in ENDED:
            if job.current is not None:
                outcome = "complete" if status.state == "done" else f"the job {status.state}: {status.reason}"
                self._close(job.current, status.t, arrival_s, outcome, final=status)
                job.current = None
            job.ended = True
            if job.wanted:
                self.counters.jobs_ended += 1

    # ------------------------------------------------------------------ time passing

    def poll(self, now_s: float) -> None:
        """Assign the data held longer than ``hold_s``; write the passes that ended before that."""
        hold = self.settings.hold_s
        while self._held and self._held[0][0] + hold <= now_s:
            self._assign(*self._held.popleft())
        for p in list(self._passes):
            if p.outcome and p.close_arrival + hold <= now_s:
                self._finish(p)

    def close(self, now_s: float, reason: str = "the recorder stopped before the pass ended") -> None:
        """Assign everything held, write the passes that ended, discard the open ones."""
        while self._held:
            self._assign(*self._held.popleft())
        for p in list(self._passes):
            if not p.outcome:
                p.outcome = reason
            self._finish(p)

    @property
    def busy(self) -> bool:
        """A pass has ended but is not written yet (its hold time is running)."""
        return any(p.outcome for p in self._passes)

    def job_finished(self, job_id: str) -> bool:
        job = self._jobs.get(job_id)
        return job is not None and job.ended

    def stats(self) -> dict:
        return {**asdict(self.counters), "open_passes": sum(1 for p in self._passes if not p.outcome),
                "held_messages": len(self._held)}

    # ------------------------------------------------------------------ passes

    def _boundary(self, t_event: float) -> tuple[dict[str, float], dict[str, str]]:
        tol = self.settings.clock_tolerance_s
        where, clock = {}, {}
        for s in STREAMS:
            latest = self._latest_t.get(s)
            if latest is None or abs(latest - t_event) <= tol:
                where[s], clock[s] = t_event, "controller"
            else:
                where[s], clock[s] = latest, "arrival"
                if s not in self._warned:
                    self._warned.add(s)
                    self._say(f"warning: {s} messages carry t = {latest:.3f} s but the controller's job events "
                              f"t = {t_event:.3f} s: not one clock (different hosts?); passes are cut on that "
                              "stream by arrival, and its t are stored as they are (see the arrival_* logs)")
        return where, clock

    def _open(self, job: _Job, status) -> _Pass:
        start, clock = self._boundary(status.t)
        target = float(status.metrics.get("target_force_n", math.nan))
        p = _Pass(job.job_id, job.passes, status.reason, start, clock, status.t,
                  target_force_n=target if target > 0 else math.nan,
                  ramp_s=float(status.metrics.get("ramp_s", 0.0)))
        self._passes.append(p)
        return p

    def _close(self, p: _Pass, t_event: float, arrival_s: float, outcome: str, final=None) -> None:
        p.end, clock = self._boundary(t_event)
        p.clock = {s: "controller" if p.clock[s] == clock[s] == "controller" else "arrival" for s in STREAMS}
        p.end_t, p.close_arrival, p.outcome = t_event, arrival_s, outcome
        if final is not None:  # the controller's job result (its metrics are on the F/T force)
            p.job_result = {"state": final.state, "reason": final.reason, "metrics": dict(final.metrics)}

    def _trial_name(self, p: _Pass) -> str:
        base = _SAFE_NAME.sub("_", p.job_id).strip("._") or "job"
        base = f"{base}_pass{p.index:02d}"
        name, k = base, 1
        while name in self._names or self.dataset.is_complete(name):
            k += 1
            name = f"{base}_{k}"
        self._names.add(name)
        return name

    def _begin(self, p: _Pass, sample_rate_hz: int) -> None:
        if not math.isfinite(p.target_force_n):
            self._say(f"pass {p.index} of job {p.job_id!r}: its job events carry no target_force_n: "
                      "target_force_n = NaN")
        meta = {**self.metadata, "source": "afrg dataset record (live cell over Zenoh)", "job_id": p.job_id,
                "pass_index": p.index, "pass_label": p.label, "pass_start_t_s": p.start_t, "ramp_s": p.ramp_s,
                "recorder": to_dict(self.settings)}
        mode = "continuous" if p.ramp_s > 0.0 else "intermittent"
        p.writer = self.dataset.begin_trial(self._trial_name(p), mode=mode, target_force_n=p.target_force_n,
                                            audio_sample_rate_hz=sample_rate_hz,
                                            audio_dtype=self.settings.audio_dtype, metadata=meta)
        p.sample_rate_hz = sample_rate_hz
        pending, p.pending = p.pending, []
        for stream, msg, arrival, wall in pending:
            self._write(p, stream, msg, arrival, wall)

    def _assign(self, arrival_s: float, stream: str, msg, wall_s: float) -> None:
        t = msg.t
        for p in self._passes:
            if p.contains(stream, t):
                self._append(p, stream, msg, arrival_s, wall_s)
                return
        if any(p.contains(stream, t) for p in self._done_passes):
            self.counters.late += 1

    def _append(self, p: _Pass, stream: str, msg, arrival_s: float, wall_s: float) -> None:
        if p.unusable:
            return
        if stream == "audio":
            if msg.samples.size == 0:
                return
            fs = int(msg.sample_rate_hz)
            if p.writer is None:
                self._begin(p, fs)
                p.audio_source = msg.source
                p.envelope = EnvelopeBuilder(fs, msg.t)
            elif fs != p.sample_rate_hz:
                p.unusable = f"the audio sample rate changed from {p.sample_rate_hz} to {fs} Hz"
                return
            if p.next_sample is not None:
                missing = msg.start_sample - p.next_sample
                if missing < 0:
                    p.unusable = (f"audio start_sample went back by {-missing} samples (the audio source "
                                  "restarted)")
                    return
                if missing > self.settings.max_audio_gap_s * fs:
                    p.unusable = (f"an audio gap of {missing / fs:.3f} s exceeds record.max_audio_gap_s = "
                                  f"{self.settings.max_audio_gap_s:g} s")
                    return
                if missing:
                    self.counters.audio_gaps += 1
                    self.counters.audio_gap_samples += missing
                    p.envelope.feed(np.zeros(missing))  # zero-filled as in the trial
            p.envelope.feed(msg.samples)
            p.next_sample = msg.start_sample + msg.samples.size
            p.chunks += 1
        elif stream == "force":
            if msg.t < p.last_force_t:
                self.counters.out_of_order += 1
                return
            p.last_force_t = msg.t
            if not p.force_rows:
                # the pass starts out of contact (at the safe height, or the job's start pose):
                # its first reading biases the labels, as a lab biases the sensor before a job
                p.ft_bias = (msg.normal_force_n, msg.force_n.copy(), msg.torque_nm.copy())
            p.force_rows += 1
            p.force_trace.append((msg.t, msg.normal_force_n - p.ft_bias[0]))
        if p.writer is None:
            p.pending.append((stream, msg, arrival_s, wall_s))
        else:
            self._write(p, stream, msg, arrival_s, wall_s)

    def _write(self, p: _Pass, stream: str, msg, arrival_s: float, wall_s: float) -> None:
        w = p.writer
        if stream == "audio":
            w.record(audio=msg)
            w.append_log("arrival_audio", t_s=msg.t, tick=msg.tick, start_sample=msg.start_sample,
                         samples=msg.samples.size, arrival_mono_s=arrival_s, arrival_wall_s=wall_s)
        elif stream == "force":
            b_n, b_f, b_t = p.ft_bias
            w.append_wrench(msg.t, msg.tick, msg.normal_force_n - b_n, msg.force_n - b_f, msg.torque_nm - b_t)
            w.append_log("arrival_force", t_s=msg.t, tick=msg.tick, arrival_mono_s=arrival_s, arrival_wall_s=wall_s)
        elif stream == "robot":
            w.record(robot_state=msg)
        elif stream == "truth":
            w.record(truth=msg)

    def _finish(self, p: _Pass) -> None:
        if p.finished:
            return
        p.finished = True
        pending, p.pending = p.pending, []  # kept for late-data detection: drop the content
        self._passes.remove(p)
        self._done_passes.append(p)
        what = f"pass {p.index} ({p.label or 'no label'}) of job {p.job_id!r}"
        keep = p.outcome == "complete" and not p.unusable
        if keep and p.writer is None:
            self.counters.skipped_no_audio += 1
            self._say(f"{what}: no audio arrived on audio/raw during the pass, not written (a trial without "
                      "audio cannot train the estimator: is the microphone's `afrg audio --publish-raw`, or "
                      f"robot_sim, running on this cell?); {p.force_rows} force samples seen, {len(pending)} "
                      "messages in all")
            return
        if keep and p.force_rows == 0:
            p.writer.abort()
            self.counters.skipped_no_force += 1
            self._say(f"{what}: no F/T force arrived on force/measured during the pass, not written "
                      "(a trial needs the measured force as its label)")
            return
        if not keep:
            if p.writer is not None:
                p.writer.abort()
            self.counters.discarded += 1
            self._say(f"{what}: discarded ({p.unusable or p.outcome})")
            return
        offset = self._measure_offset(p)
        p.writer.update_metadata({"pass_end_t_s": p.end_t, "clock": p.clock, "audio_source": p.audio_source,
                                  "audio_chunks": p.chunks, "job_result": p.job_result, "audio_offset": offset,
                                  "audio_offset_recording": combine(self.offsets)})
        samples = p.writer.audio_samples
        path = p.writer.finish()
        self.written.append(path)
        self.counters.trials_written += 1
        self.counters.audio_s += samples / p.sample_rate_hz
        self._say(f"wrote {path.name}: {samples / p.sample_rate_hz:.2f} s of audio, {p.force_rows} force samples, "
                  f"audio-to-F/T lag {offset['lag_ms']:.1f} ms (quality {offset['quality']:.2f})"
                  + (f": {offset['reason']}" if offset["reason"] else ""))

    def _measure_offset(self, p: _Pass) -> dict:
        """The pass's audio-to-F/T lag from its signals (:func:`afrg_estimator.offset.measure_pass`),
        added to the recording's (:attr:`offsets`)."""
        env_t, env = p.envelope.envelope()
        force = np.array(p.force_trace, dtype=float).reshape(-1, 2)
        offset = measure_pass(env_t, env, force[:, 0], force[:, 1], max_lag_s=self.settings.offset_max_lag_s,
                              min_quality=self.settings.offset_min_quality)
        self.offsets.append(offset)
        return offset

    def _say(self, line: str) -> None:
        self._log(line)


# --------------------------------------------------------------------------------------------
# the Zenoh adapter


def run_record(config: RecordConfig, out: str | Path, *, log: Callable[[str], None] | None = None,
               on_ready: Callable[[], None] | None = None, stop: threading.Event | None = None) -> dict:
    """Record trials from the cell of ``config`` into the dataset directory ``out``; return a summary.

    Runs until the ``[record]`` stop condition (``jobs``, ``job_id``, ``max_duration_s``) or
    SIGTERM / SIGINT. ``on_ready()`` is called once the cell's audio and F/T force reach the
    recorder (its subscriptions are in place): a job started then is recorded from its first event.
    ``stop`` set ends the recording as a signal does (for a recorder run in a thread).
    """
    from afrg_shared.messages import AudioChunk, JobStatus, ProcessTruth, RobotState, Wrench
    from afrg_shared.runtime import Service

    from .dataset import DatasetRecorder

    log = log or (lambda line: print(f"afrg dataset record: {line}", file=sys.stderr, flush=True))
    s = config.record
    dataset = DatasetRecorder(out)  # also deletes the partial trial of a killed recording
    metadata = {"cell": config.cell, "source_host": socket.gethostname(),
                "zenoh_connect": list(config.zenoh.connect), "zenoh_listen": list(config.zenoh.listen)}
    core = LiveRecorder(dataset, s, metadata=metadata, log=log)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    wall0, t0 = time.time(), time.monotonic()
    with Service(SERVICE_NAME, config) as svc:
        keys = svc.keys
        for key, cls, stream in ((keys.audio_raw, AudioChunk, "audio"), (keys.force_measured, Wrench, "force"),
                                 (keys.robot_state, RobotState, "robot"), (keys.process_truth, ProcessTruth, "truth")):
            svc.subscribe(key, cls, lambda m, stream=stream: inbox.put((stream, m, time.monotonic(), time.time())))
        svc.subscribe(keys.job_events, JobStatus, lambda m: inbox.put(("status", m, time.monotonic(), 0.0)))

        svc.add_stats("record", core.stats)
        log(f"recording cell {config.cell!r} into {Path(out)} ("
            + (f"job {s.job_id!r}" if s.job_id else "every job")
            + (f", stop after {s.jobs} job(s)" if s.jobs else "")
            + (f", at most {s.max_duration_s:g} s" if s.max_duration_s else "") + ")")
        flowing = (keys.audio_raw, keys.force_measured)
        stop_reason = ""
        stop_at = math.inf
        while True:
            batch = []
            try:
                batch.append(inbox.get(timeout=0.05))
            except queue.Empty:
                pass
            while batch and len(batch) < 2000:  # bounded: poll() runs even when the inbox never empties
                try:
                    batch.append(inbox.get_nowait())
                except queue.Empty:
                    break
            for kind, msg, arrival, wall in batch:
                if kind == "status":
                    core.on_status(msg, arrival)
                else:
                    core.on_data(kind, msg, arrival, wall)
            now = time.monotonic()
            core.poll(now)
            if on_ready is not None and all(svc.counters(k).received for k in flowing):
                on_ready()
                on_ready = None
            if svc.stop_event.is_set() or (stop is not None and stop.is_set()):
                stop_reason = stop_reason or "signal"
                break
            if not stop_reason:
                if s.jobs and core.counters.jobs_ended >= s.jobs:
                    stop_reason = f"{core.counters.jobs_ended} job(s) ended"
                elif s.job_id and core.job_finished(s.job_id):
                    stop_reason = f"job {s.job_id!r} ended"
                elif s.max_duration_s and now - t0 >= s.max_duration_s:
                    stop_reason = f"max duration {s.max_duration_s:g} s"
                    break
                if stop_reason:
                    stop_at = now + s.hold_s + 5.0  # the last pass is written after its hold time
            if stop_reason and (not core.busy or now >= stop_at):
                break
        core.close(time.monotonic())
        streams = (keys.audio_raw, keys.force_measured, keys.robot_state, keys.process_truth, keys.job_events)
        invalid = sum(svc.counters(k).invalid for k in streams)
        handler_errors = sum(svc.counters(k).dropped for k in streams)
    c = core.counters
    return {**asdict(c), "path": str(out), "trials": [p.name for p in core.written], "invalid": invalid,
            "handler_errors": handler_errors, "dropped": invalid + handler_errors + c.late + c.out_of_order,
            "stop_reason": stop_reason, "wall_s": time.time() - wall0, "audio_offset": combine(core.offsets)}


def format_summary(summary: dict) -> str:
    return (f"{summary['path']}: {summary['trials_written']} trial(s) written ({summary['audio_s']:.1f} s of "
            f"audio, {summary['audio_gaps']} audio gap(s) of {summary['audio_gap_samples']} samples in total), "
            f"{summary['skipped_no_audio']} pass(es) skipped without audio, {summary['skipped_no_force']} "
            f"without force, {summary['discarded']} discarded, {summary['missed_passes']} missed; "
            f"{summary['dropped']} message(s) dropped ({summary['invalid']} invalid, {summary['late']} late, "
            f"{summary['out_of_order']} out of order, {summary['handler_errors']} handler errors); "
            f"audio-to-F/T lag {summary['audio_offset']['lag_ms']:.1f} ms (median of "
            f"{summary['audio_offset']['passes_measured']} pass(es)); stopped: {summary['stop_reason'] or 'end'}")


def main(argv: Sequence[str] | None = None) -> int:
    """``afrg dataset record`` (called by ``afrg dataset``)."""
    from afrg_shared.cli import config_from_args, service_parser, toml_str
    from afrg_shared.runtime import configure_logging

    from .dataset import DatasetError

    p = service_parser("afrg dataset record",
                       "Record training trials (raw audio, F/T wrench, robot state, job metadata) from a running "
                       "cell over Zenoh: one trial per job pass, written when the pass ends. Run the jobs with "
                       "F/T feedback (afrg controller --feedback ft) and submit them with afrg grind.")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory (created; complete trials kept)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--job-id", metavar="ID", help="record only this job, and stop when it has ended")
    which.add_argument("--all-jobs", action="store_true", help="record every job (the default)")
    p.add_argument("--jobs", type=int, metavar="N", help="stop once N recorded jobs have ended")
    p.add_argument("--max-duration-s", type=float, metavar="S", help="stop after S seconds (wall clock)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    a = p.parse_args(argv)
    extra = []
    if a.job_id:
        extra.append(f"record.job_id={toml_str(a.job_id)}")
    if a.jobs is not None:
        extra.append(f"record.jobs={a.jobs}")
    if a.max_duration_s is not None:
        extra.append(f"record.max_duration_s={a.max_duration_s}")
    try:
        config = config_from_args(RecordConfig, a, extra_overrides=extra)
    except ConfigError as exc:
        print(f"afrg dataset record: {exc}", file=sys.stderr)
        return 2
    configure_logging(config.log_level)
    try:
        summary = run_record(config, a.out)
    except (DatasetError, OSError) as exc:
        print(f"afrg dataset record: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_summary(summary))
    return 0


__all__ = ["RecordSettings", "RecordConfig", "RecordCounters", "LiveRecorder", "run_record", "format_summary",
           "main"]
