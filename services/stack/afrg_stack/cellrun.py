"""One simulated cell, a sequence of grinding jobs, every per-tick stream recorded.

Two backends run the same :class:`CellRunSpec` and return the same :class:`RunRecord`:

- :func:`run_on_stack`: the real stack on loopback — router, ``robot-sim``, ``audio``, one
  ``estimator`` process per estimator kind, ``controller`` — each a separate process started
  with :func:`afrg_stack.up.service_argv`, lock-step, the streams recorded over Zenoh by
  :class:`afrg_stack.recorder.StreamRecorder` (plus the per-estimator split it does not keep);
- :func:`run_in_process`: the same cores composed directly — :class:`SimulatedCell`, the audio
  service's :class:`PsdFramer`, the estimator cores, the controller core in
  :class:`afrg_controller.harness.ClosedLoop` with a feedback callable.

Lock-step makes both deterministic. The one input the stack does not fix is *when* a job
request reaches the controller (the simulator ticks idle until then), so the stack records the
tick each job started at (:attr:`RunRecord.start_ticks`) and the in-process run can be given the
same ticks; then both see the same physics, noise and audio sample for sample.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from afrg_shared.messages import JobRequest, JobStatus

TERMINAL_STATES = ("done", "failed", "refused", "stopped")
#: Lock-step waits of the experiments' stack. The defaults (controller 0.25 s for the tick's
#: feedback, robot_sim 1 s for the command) keep an interactive stack responsive when a service
#: dies; on this shared 2-core machine an estimator sometimes needs longer than 0.25 s for one
#: frame, and the controller then steps on the previous estimate: the run is no longer the
#: deterministic lock-step run. Long waits cost nothing while every service is alive.
FEEDBACK_WAIT_S = 5.0
LOCKSTEP_TIMEOUT_S = 15.0
#: in-process default: idle ticks before the first job (the estimators' stacks fill meanwhile)
DEFAULT_FIRST_IDLE_TICKS = 60
#: idle ticks between jobs (both backends wait at least this long): the arm comes to rest to the
#: last bit after a retract, so the robot state a new job starts from does not depend on whether
#: the stack's controller handled the request before or after the next tick's state arrived
DEFAULT_IDLE_TICKS = 150


@dataclass(frozen=True)
class CellRunSpec:
    """A fresh simulated cell and the jobs run on it, one after another."""

    name: str
    scenario_path: str
    seed: int
    feedback: str  # "ft" | "acoustic" | "baseline"
    jobs: tuple[JobRequest, ...]
    model_path: str
    estimators: tuple[str, ...] = ()  # estimator kinds recorded ("psdregnet", "baseline")
    control_rate_hz: float = 100.0
    audio_overrides: tuple[str, ...] = ()  # ``audio.x=value`` settings of the audio service
    controller_overrides: tuple[str, ...] = ()  # ``controller.x=value`` settings of the controller

    def __post_init__(self) -> None:
        needed = {"acoustic": "psdregnet", "baseline": "baseline"}.get(self.feedback)
        if needed and needed not in self.estimators:
            object.__setattr__(self, "estimators", (*self.estimators, needed))

    @property
    def sim_seconds(self) -> float:
        """Rough simulated length (for progress bars): contact time plus transits."""
        total = 0.0
        for job in self.jobs:
            if job.job == "line":
                total += job.length_m / max(job.feed_rate_m_s, 1e-9) + 6.0
            else:
                n = 1 if job.points_m is None else len(job.points_m)
                total += n * job.repetitions * (job.duration_s + 5.0)
        return total


@dataclass
class RunRecord:
    """Per-tick series of one cell run (NaN where a stream had no sample: ``measured_n`` is all
    NaN on a cell without F/T sensor) and its job events."""

    spec: CellRunSpec
    backend: str
    ticks: np.ndarray
    t_s: np.ndarray
    measured_n: np.ndarray
    fn_true_n: np.ndarray
    mu: np.ndarray
    sharpness: np.ndarray
    tool_speed_rad_s: np.ndarray
    estimates: dict[str, np.ndarray]
    statuses: list[JobStatus]
    depth_x_mm: np.ndarray  # world x of each depth cell centre (mm)
    depth_mm: np.ndarray  # the final depth profile
    start_ticks: list[int]
    wall_s: float
    extra: dict = field(default_factory=dict)
    def final_status(self, job_id: str) -> JobStatus | None:
        for s in reversed(self.statuses):
            if s.job_id == job_id and s.state in TERMINAL_STATES:
                return s
        return None


def check_ft_feedback(spec: CellRunSpec) -> None:
    """Refuse F/T feedback on a cell without F/T sensor (its scenario's ``ft_sensor.enabled =
    false``): that loop would have no feedback at all. Raises :class:`ValueError`."""
    if spec.feedback != "ft":
        return
    from afrg_robot_sim.cell import load_scenario

    if not load_scenario(spec.scenario_path or None).ft_sensor.enabled:
        raise ValueError(f"{spec.name}: feedback 'ft' needs the cell's F/T sensor, but the scenario "
                         f"{spec.scenario_path} has ft_sensor.enabled = false")


def _series(values: dict[int, float], ticks: np.ndarray) -> np.ndarray:
    return np.array([values.get(int(k), np.nan) for k in ticks], dtype=float)


def _depth_axis(x0_m: float, dx_m: float, n: int) -> np.ndarray:
    return (x0_m + dx_m * np.arange(n)) * 1e3


# ============================================================================ in process


def _in_process_parts(spec: CellRunSpec):
    """Cell, framer, estimators and controller, configured as the services configure them."""
    import torch

    from afrg_audio.config import AudioServiceConfig
    from afrg_audio.stream import PsdFramer
    from afrg_controller.config import ControllerConfig
    from afrg_controller.controller import Controller
    from afrg_estimator.core import make_estimator
    from afrg_estimator.modelfile import load_model
    from afrg_robot_sim.cell import SimulatedCell, load_scenario
    from afrg_shared.config import load_config

    torch.set_num_threads(1)  # the estimator service runs one intra-op thread: same arithmetic
    rate = spec.control_rate_hz
    scenario = load_scenario(spec.scenario_path, overrides=[f"seed={spec.seed}"])
    cell = SimulatedCell(scenario, control_rate_hz=rate)
    audio_cfg = load_config(AudioServiceConfig, overrides=[f"time.control_rate_hz={rate}", *spec.audio_overrides],
                            env={})
    framer = PsdFramer(audio_cfg.psd_stream(), "lockstep")
    estimators = {}
    if spec.estimators:
        bundle = load_model(Path(spec.model_path))
        estimators = {kind: make_estimator(kind, bundle) for kind in spec.estimators}
    settings = load_config(ControllerConfig, overrides=[*spec.controller_overrides,
                                                        f'controller.feedback="{spec.feedback}"'], env={}).controller
    disc = None
    if audio_cfg.audio.disc_life.enabled:  # the audio service's disc-life tracker (service.disc_life_sink)
        from afrg_audio.disc_life import DiscLifeTracker, load_wear_model

        st = audio_cfg.audio.disc_life
        disc = DiscLifeTracker(st, load_wear_model(st).material(st.material), audio_cfg.audio.sample_rate_hz)
    return cell, framer, estimators, Controller(settings, rate), disc


def run_in_process(spec: CellRunSpec, *, start_ticks: Sequence[int] | None = None,
                   progress: Callable[[float], None] | None = None, max_job_s: float = 1800.0) -> RunRecord:
    """Run ``spec`` with the cores composed in this process.

    ``start_ticks[j]``: the tick after which job ``j`` is requested (as the stack recorded it);
    default: :data:`DEFAULT_FIRST_IDLE_TICKS` idle ticks first, :data:`DEFAULT_IDLE_TICKS` between.
    ``progress(dt_s)`` is called with simulated seconds as they pass.
    """
    from afrg_audio.free_speed import NOT_FREE_STATES, ReferencedEncoder
    from afrg_audio.stream import AudioBlock
    from afrg_controller.controller import PHASE_STATE
    from afrg_controller.harness import ClosedLoop

    check_ft_feedback(spec)
    wall0 = time.perf_counter()
    cell, framer, estimators, controller, disc = _in_process_parts(spec)
    rate = spec.control_rate_hz
    est: dict[str, dict[int, float]] = {k: {} for k in estimators}
    extra: dict[str, dict[int, float]] = {"mu": {}, "sharpness": {}, "tool_speed": {}}
    last_tick = [0]

    def feedback(obs) -> float | None:
        chunk = obs.audio
        block = AudioBlock(start_sample=chunk.start_sample, samples=chunk.samples,
                           sample_rate_hz=chunk.sample_rate_hz, t=chunk.t, tick=chunk.tick, source=chunk.source)
        if isinstance(framer.stream.encoder, ReferencedEncoder):
            # as the audio service learns it from the job events: may the tool touch the work now?
            framer.stream.encoder.free = (controller.job is None
                                          or PHASE_STATE[controller.phase] not in NOT_FREE_STATES)
        frames = framer.process(block)
        if disc is not None:
            _step_disc(disc, controller, frames, chunk.samples, framer, rate)
        values: dict[str, float | None] = {}
        for frame in frames:
            for kind, e in estimators.items():
                r = e.step(frame.psd, gap=frame.gap, tick=frame.tick)
                values[kind] = r.force_n if r.valid else None
                if r.valid:
                    est[kind][frame.tick] = r.force_n
        tr = obs.truth
        extra["mu"][obs.tick] = tr.mu
        extra["sharpness"][obs.tick] = tr.sharpness
        extra["tool_speed"][obs.tick] = tr.tool_speed_rad_s
        if progress is not None and obs.tick > last_tick[0]:
            progress((obs.tick - last_tick[0]) / rate)
            last_tick[0] = obs.tick
        if spec.feedback == "ft":
            return obs.wrench.normal_force_n
        return values.get("psdregnet" if spec.feedback == "acoustic" else "baseline")

    loop = ClosedLoop(controller, _ServiceClock(cell, rate), feedback=feedback)
    statuses: list[JobStatus] = []
    used_ticks: list[int] = []
    for j, request in enumerate(spec.jobs):
        # idle (zero commands) until the job's start tick; the last stepped tick is last_obs.tick
        if start_ticks is not None:
            target = int(start_ticks[j])
        else:
            target = loop.last_obs.tick + (DEFAULT_FIRST_IDLE_TICKS if j == 0 else DEFAULT_IDLE_TICKS)
        if j == 0 and loop.last_obs is loop.obs:  # nothing stepped yet: step tick 0
            loop.run(1, until=lambda _: True)
        while loop.last_obs.tick < target:
            loop.run(target - loop.last_obs.tick, until=lambda _: False)
        k = loop.last_obs.tick
        reply = controller.handle_request(request, k / rate)
        statuses.append(reply)
        used_ticks.append(k)
        if reply.state == "refused":
            raise RuntimeError(f"{spec.name}: job {request.job_id} refused: {reply.reason}")
        loop.trace.events.extend(controller.drain_events())
        loop.run(int(max_job_s * rate))
    loop.run(1, until=lambda _: True)  # the tick after the job's end, as the stack records it
    statuses = _dedupe(statuses + loop.trace.events)
    tr = loop.trace.arrays()
    ticks = np.rint(tr["t_s"] * rate).astype(int)
    lt = loop.last_obs.truth
    depth = np.asarray(lt.depth_mm, dtype=float)
    return RunRecord(
        spec=spec, backend="in-process", ticks=ticks, t_s=tr["t_s"].astype(float),
        measured_n=tr["measured_n"].astype(float), fn_true_n=tr["fn_true_n"].astype(float),
        mu=_series(extra["mu"], ticks), sharpness=_series(extra["sharpness"], ticks),
        tool_speed_rad_s=_series(extra["tool_speed"], ticks),
        estimates={k: _series(v, ticks) for k, v in est.items()}, statuses=statuses,
        depth_x_mm=_depth_axis(lt.depth_x0_m, lt.depth_dx_m, depth.size), depth_mm=depth,
        start_ticks=used_ticks, wall_s=time.perf_counter() - wall0)


def _step_disc(disc, controller, frames, samples, framer, rate: float) -> None:
    """The disc-life tracker on a chunk's frames, its state handed to the controller as the
    controller service takes a DiscState (there it arrives asynchronously: a tick later at most)."""
    from afrg_audio.disc_life import frames_free_speed_hz
    from afrg_shared.spectrum import peak_frequency

    free_hz = frames_free_speed_hz(framer.stream.encoder)  # as the audio service computes it
    for i, frame in enumerate(frames):
        peak = None if frame.gap else peak_frequency(frame.psd, frame.f_start_hz, frame.df_hz)
        est = disc.step(frame.tick, frame.t, peak, samples if i == len(frames) - 1 else np.zeros(0), free_hz)
        if est is not None:
            controller.update_disc(frame.tick / rate, est.mu_predicted, est.mu_new, est.replace, est.life_used)


class _ServiceClock:
    """The cell with observations stamped ``tick / rate``, the clock the services use.

    The simulator stamps ``tick * period``; the controller service stamps its inputs and steps
    with ``tick / rate``. The two differ in the last bit, which a line job's reference
    (``start + v_f (t - t_grind)``) turns into a different trajectory.
    """

    def __init__(self, cell, rate_hz: float) -> None:
        self.cell = cell
        self.rate_hz = rate_hz

    def _stamp(self, obs):
        obs.t = obs.tick / self.rate_hz
        return obs

    def reset(self):
        return self._stamp(self.cell.reset())

    def step(self, dq):
        return self._stamp(self.cell.step(dq))


def _sets(overrides: Sequence[str]) -> list[str]:
    return [arg for o in overrides for arg in ("--set", o)]


def _dedupe(statuses: list[JobStatus]) -> list[JobStatus]:
    seen, out = set(), []
    for s in statuses:
        key = (s.job_id, s.state, s.t, s.reason)
        if key not in seen:
            seen.add(key)
            out.append(s)
    return sorted(out, key=lambda s: s.t)


# ============================================================================ on the stack


class LoopbackStack:
    """Router + the services of one :class:`CellRunSpec`, as processes; stopped by PID on exit."""

    def __init__(self, spec: CellRunSpec, log_dir: Path, cell: str = "cell0", start_timeout_s: float = 240.0):
        self.spec = spec
        self.log_dir = Path(log_dir)
        self.cell = cell
        self.start_timeout_s = start_timeout_s
        self.procs = []
        self.session = None
        self.endpoint = ""

    def _argv(self) -> list[tuple[str, list[str]]]:
        from .up import UpOptions, service_argv

        s = self.spec
        opts = UpOptions(feedback=s.feedback, scenario=s.scenario_path, seed=s.seed,
                         control_rate_hz=s.control_rate_hz, model=s.model_path, cell=self.cell, out=self.log_dir)
        waits = ["audio", "controller"] + (["estimator"] if s.estimators else [])
        sim = service_argv("robot_sim", opts, self.endpoint) + [
            "--set", "robot_sim.wait_for_services=[" + ",".join(f'"{w}"' for w in waits) + "]",
            "--set", f"time.lockstep_timeout_s={LOCKSTEP_TIMEOUT_S}"]
        out = [("robot_sim", sim), ("audio", service_argv("audio", opts, self.endpoint) + _sets(s.audio_overrides))]
        for kind in s.estimators:
            kind_opts = dataclasses.replace(opts, feedback="baseline" if kind == "baseline" else "acoustic")
            out.append((f"estimator_{kind}", service_argv("estimator", kind_opts, self.endpoint)))
        out.append(("controller", service_argv("controller", opts, self.endpoint) + [
            "--set", f"controller.feedback_wait_s={FEEDBACK_WAIT_S}"] + _sets(s.controller_overrides)))
        return out

    def __enter__(self) -> "LoopbackStack":
        from afrg_shared.config import ZenohSettings
        from afrg_shared.keys import CellKeys
        from afrg_shared.procs import ManagedProcess, free_port
        from afrg_shared.session import open_session

        from .launch import start_router, wait_for_services

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = CellKeys(self.cell)
        try:
            self.procs.append(start_router(self.endpoint, self.cell, self.log_dir))
            self.session = open_session(ZenohSettings(connect=[self.endpoint]))
            for name, argv in self._argv():
                self.procs.append(ManagedProcess(name, argv, log_dir=self.log_dir))
            wanted = {"robot_sim", "audio", "controller"} | ({"estimator"} if self.spec.estimators else set())
            wait_for_services(self.session, self.keys, wanted, self.procs, self.start_timeout_s)
        except BaseException:
            self.close()
            raise
        return self

    def dead(self) -> list[str]:
        return [p.name for p in self.procs if not p.alive()]

    def close(self) -> None:
        from .launch import stop_all

        stop_all(self.procs, self.session)
        self.session, self.procs = None, []

    def __exit__(self, *exc) -> None:
        self.close()


class _ExtraRecorder:
    """What StreamRecorder does not keep: estimates per estimator, μ and sharpness per tick."""

    def __init__(self, session, keys) -> None:
        import threading

        from afrg_shared.messages import ForceEstimate, MessageError, ProcessTruth

        self.lock = threading.Lock()
        self.estimates: dict[str, dict[int, float]] = {}
        self.seen: dict[str, int] = {}  # estimator -> newest tick with any (valid or not) estimate
        self.mu: dict[int, float] = {}
        self.sharpness: dict[int, float] = {}

        def on_estimate(sample) -> None:
            try:
                msg = ForceEstimate.decode(sample.payload.to_bytes())
            except MessageError:
                return
            with self.lock:
                self.seen[msg.estimator] = max(self.seen.get(msg.estimator, -1), msg.tick)
                if msg.valid:
                    self.estimates.setdefault(msg.estimator, {})[msg.tick] = msg.force_n

        def on_truth(sample) -> None:
            try:
                msg = ProcessTruth.decode(sample.payload.to_bytes())
            except MessageError:
                return
            with self.lock:
                self.mu[msg.tick] = msg.mu
                self.sharpness[msg.tick] = msg.sharpness

        self.subs = [session.declare_subscriber(keys.force_estimate, on_estimate),
                     session.declare_subscriber(keys.process_truth, on_truth)]

    def valid_from(self, kind: str) -> int:
        with self.lock:
            return len(self.estimates.get(kind, {}))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def run_on_stack(spec: CellRunSpec, log_dir: Path, *, progress: Callable[[float], None] | None = None,
                 max_job_s: float = 1800.0) -> RunRecord:
    """Run ``spec`` on the real stack (services over Zenoh, lock-step)."""
    from afrg_controller.grind import request_job
    from afrg_shared.procs import wait_for

    from .recorder import StreamRecorder

    check_ft_feedback(spec)
    rate = spec.control_rate_hz
    wall0 = time.perf_counter()
    with LoopbackStack(spec, log_dir) as stack:
        recorder = StreamRecorder(stack.session, stack.keys)
        extra = _ExtraRecorder(stack.session, stack.keys)
        # the estimators' stacks must be full before an acoustic job can start (the controller
        # refuses a job without current feedback); wait for valid estimates of every kind
        if not wait_for(lambda: all(extra.valid_from(k) > 0 for k in spec.estimators) or bool(stack.dead()),
                        120.0, 0.1) or stack.dead():
            raise RuntimeError(f"{spec.name}: no valid estimates (dead: {stack.dead()})")
        start_ticks: list[int] = []
        done_tick = [0]  # newest tick reported to the progress callback
        job_end_tick = 0

        def newest_tick() -> int:
            with recorder._lock:
                return max(recorder.trace.t_of_tick, default=0)

        for j, request in enumerate(spec.jobs):
            rest = DEFAULT_FIRST_IDLE_TICKS if j == 0 else job_end_tick + DEFAULT_IDLE_TICKS
            if not wait_for(lambda: newest_tick() >= rest or bool(stack.dead()), 120.0, 0.05) or stack.dead():
                raise RuntimeError(f"{spec.name}: the cell stopped ticking (dead: {stack.dead()})")
            reply = request_job(stack.session, stack.keys, request, timeout_s=10.0, ready_timeout_s=30.0)
            if reply.state in ("refused", "failed"):
                raise RuntimeError(f"{spec.name}: job {request.job_id} {reply.state}: {reply.reason}")
            start_ticks.append(int(round(reply.t * rate)))
            deadline = time.monotonic() + max_job_s * 4 + 120.0
            final = None
            while final is None:
                final = recorder.wait_for_status(request.job_id, set(TERMINAL_STATES), 0.5)
                if progress is not None:
                    tick = newest_tick()
                    if tick > done_tick[0]:
                        progress((tick - done_tick[0]) / rate)
                        done_tick[0] = tick
                if final is None and (time.monotonic() > deadline or stack.dead()):
                    raise RuntimeError(f"{spec.name}: job {request.job_id} did not finish "
                                       f"(dead services: {stack.dead()}; logs in {log_dir})")
            job_end_tick = int(round(final.t * rate))
        # the estimators lag the loop when they do not pace it (F/T feedback): let them catch up
        end_tick = newest_tick()
        wait_for(lambda: all(extra.seen.get(k, -1) >= end_tick for k in spec.estimators), 30.0, 0.1)
        recorder.close()
        extra.close()
        from afrg_shared.runtime import query_stats

        missed = query_stats(stack.session, stack.keys, "robot_sim") or {}
        ctl = query_stats(stack.session, stack.keys, "controller") or {}
    tr = recorder.trace
    ticks = np.array(sorted(k for k in tr.t_of_tick if k <= end_tick), dtype=int)
    lt = tr.last_truth
    depth = np.asarray(lt.depth_mm, dtype=float) if lt is not None else np.zeros(0)
    est_name = {"psdregnet": "psdregnet", "baseline": "baseline"}
    return RunRecord(
        spec=spec, backend="stack", ticks=ticks, t_s=ticks / rate,
        measured_n=_series(tr.measured, ticks), fn_true_n=_series(tr.truth_fn, ticks),
        mu=_series(extra.mu, ticks), sharpness=_series(extra.sharpness, ticks),
        tool_speed_rad_s=_series(tr.tool_speed, ticks),
        estimates={k: _series(extra.estimates.get(est_name[k], {}), ticks) for k in spec.estimators},
        statuses=_dedupe(list(tr.statuses)),
        depth_x_mm=_depth_axis(lt.depth_x0_m, lt.depth_dx_m, depth.size) if lt is not None else np.zeros(0),
        depth_mm=depth, start_ticks=start_ticks, wall_s=time.perf_counter() - wall0,
        extra={"lockstep_misses": _stat(missed, "lockstep_misses"), "stale_commands": _stat(missed, "stale_commands"),
               "controller_rejected_feedback": _stat(ctl, "rejected_feedback"), "invalid_messages": tr.invalid})


def _stat(stats, name: str) -> int | None:
    """A counter from a stats reply (flat or nested one level by section); None if absent."""
    if not isinstance(stats, dict):
        return None
    if name in stats:
        return int(stats[name])
    for value in stats.values():
        if isinstance(value, dict) and name in value:
            return int(value[name])
    return None


def run(spec: CellRunSpec, *, in_process: bool, log_dir: Path, progress=None) -> RunRecord:
    """Either backend."""
    if in_process:
        return run_in_process(spec, progress=progress)
    return run_on_stack(spec, log_dir, progress=progress)


__all__ = ["CellRunSpec", "RunRecord", "LoopbackStack", "run_in_process", "run_on_stack", "run",
           "TERMINAL_STATES", "check_ft_feedback"]
