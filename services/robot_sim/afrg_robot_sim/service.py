"""``afrg robot-sim``: the simulated cell on Zenoh, lock-step or real time (docs/architecture.md).

Lock-step: for each tick ``i`` publish ``AudioChunk``, ``Wrench`` (none with
``scenario.ft_sensor.enabled = false``), ``ProcessTruth`` and last ``RobotState`` of tick
``i``, then wait up to ``time.lockstep_timeout_s`` for ``JointCommand(tick=i)``; on timeout
count a miss and hold the last command; step to ``i+1``. Real time: step every wall-clock
period with the latest command (zero-order hold); message times are monotonic wall time. A
``safe_stop`` command stops the joints.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from afrg_shared.config import RuntimeSettings, section, setting
from afrg_shared.keys import validate_name
from afrg_shared.messages import ArmWrench, JointCommand
from afrg_shared.runtime import Service, configure_logging

from .cell import CommandError, Observation, SimulatedCell
from .scenario import Scenario

log = logging.getLogger("afrg.robot_sim")


@dataclass(frozen=True)
class RobotSimSettings:
    scenario: Scenario = section(Scenario)
    max_ticks: int = setting(0, lo=0, help="stop after publishing this tick (0: run until stopped)")
    max_sim_time_s: float = setting(0.0, lo=0.0, help="stop at this simulated time (0: no limit)")
    wait_for_services: list[str] = setting(
        default_factory=list, help="health tokens (service names) to wait for before tick 0")
    wait_timeout_s: float = setting(30.0, lo=0.0, hi=3600.0)

    def __post_init__(self) -> None:
        for name in self.wait_for_services:
            validate_name("robot_sim.wait_for_services entry", name)


@dataclass(frozen=True)
class RobotSimConfig(RuntimeSettings):
    robot_sim: RobotSimSettings = section(RobotSimSettings)


class CommandInbox:
    """Joint commands from the network: by tick (lock-step) and the latest one (real time)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._by_tick: dict[int, JointCommand] = {}
        self.latest: JointCommand | None = None
        self.stale = 0  # commands for ticks already stepped past

    def put(self, cmd: JointCommand, current_tick: int) -> None:
        with self._cond:
            if cmd.tick < current_tick:
                self.stale += 1
            else:
                self._by_tick[cmd.tick] = cmd
            self.latest = cmd
            self._cond.notify_all()

    def wait_for(self, tick: int, timeout_s: float, stop: threading.Event) -> JointCommand | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while tick not in self._by_tick and not stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining, 0.2))
            cmd = self._by_tick.pop(tick, None)
            for old in [t for t in self._by_tick if t < tick]:
                del self._by_tick[old]
            return cmd


class RobotSimRunner:
    """The adapter: one :class:`SimulatedCell` behind a :class:`Service`."""

    def __init__(self, config: RobotSimConfig, svc: Service) -> None:
        self.config = config
        self.svc = svc
        self.cell = SimulatedCell(config.robot_sim.scenario, control_rate_hz=config.time.control_rate_hz)
        self.inbox = CommandInbox()
        self.tick = 0
        self.misses = 0
        self.refused = 0
        self.late_periods = 0
        self.hold = np.zeros(6)
        keys = svc.keys
        # in Observation.iter_messages' order; a cell without F/T sensor has no Wrench to publish
        published = (keys.audio_raw, *((keys.force_measured,) if self.cell.has_ft else ()), keys.process_truth,
                     keys.robot_state)
        self._arm_pub = svc.loop_publisher(keys.force_arm) if self.cell.has_arm_wrench else None
        self._pubs = [svc.loop_publisher(k) for k in published]
        svc.subscribe(keys.robot_command, JointCommand, lambda c: self.inbox.put(c, self.tick))
        svc.add_stats("ticks", lambda: self.tick)
        svc.add_stats("lockstep_misses", lambda: self.misses)
        svc.add_stats("stale_commands", lambda: self.inbox.stale)
        svc.add_stats("clamped_commands", lambda: self.cell.clamped_commands)
        svc.add_stats("refused_commands", lambda: self.refused)
        svc.add_stats("late_periods", lambda: self.late_periods)
        svc.add_stats("mode", lambda: config.time.mode)

    # ------------------------------------------------------------------ helpers

    def _publish(self, obs: Observation, wall_t: float | None = None) -> None:
        # real time (wall_t given): stamped with monotonic wall time; each message is built
        # when its turn comes, so the audio chunk leaves before the other three are built
        pubs = iter(self._pubs)
        for msg in obs.iter_messages(wall_t, arm=self._arm_pub is not None):
            (self._arm_pub if isinstance(msg, ArmWrench) else next(pubs)).put(msg)

    def _command_vector(self, cmd: JointCommand | None) -> np.ndarray:
        if cmd is None:
            return self.hold
        if cmd.safe_stop:
            return np.zeros(6)
        try:
            return self.cell.validate_command(cmd.dq_rad_s)
        except CommandError as exc:
            self.refused += 1
            self.svc.burst_log.warning("refused", f"refused joint command of tick {cmd.tick}: {exc}")
            return self.hold

    def _done(self) -> bool:
        rs = self.config.robot_sim
        if self.svc.stop_event.is_set():
            return True
        if rs.max_ticks and self.tick >= rs.max_ticks:
            return True
        return bool(rs.max_sim_time_s) and self.tick * self.cell.period_s >= rs.max_sim_time_s - 1e-12

    def wait_for_peers(self) -> bool:
        rs = self.config.robot_sim
        deadline = time.monotonic() + rs.wait_timeout_s
        for name in rs.wait_for_services:
            key = self.svc.keys.health(name)
            while not self.svc.stop_event.is_set():
                alive = any(r.ok is not None for r in self.svc.session.liveliness().get(key, timeout=0.5))
                if alive:
                    break
                if time.monotonic() > deadline:
                    log.error("service %s did not come up within %.1f s", name, rs.wait_timeout_s)
                    return False
                time.sleep(0.05)
        return not self.svc.stop_event.is_set()

    # ------------------------------------------------------------------ loops

    def run_lockstep(self) -> None:
        timeout = self.config.time.lockstep_timeout_s
        obs = self.cell.reset()
        self.tick = 0
        self._publish(obs)
        while not self._done():
            cmd = self.inbox.wait_for(self.tick, timeout, self.svc.stop_event)
            if self.svc.stop_event.is_set():
                break
            if cmd is None:
                self.misses += 1
                self.svc.burst_log.warning("miss", f"no command for tick {self.tick} within {timeout} s; "
                                                   "holding the last one")
            dq = self._command_vector(cmd)
            self.hold = dq
            obs = self.cell.step(dq)
            self.tick = obs.tick
            self._publish(obs)

    def run_realtime(self) -> None:
        period = self.cell.period_s
        obs = self.cell.reset()
        self.tick = 0
        self._publish(obs, time.monotonic())
        deadline = time.monotonic() + period
        while not self._done():
            now = time.monotonic()
            if now < deadline:
                self.svc.stop_event.wait(deadline - now)
                if self.svc.stop_event.is_set():
                    break
            elif now > deadline + period:
                self.late_periods += 1  # a whole period late: resynchronise instead of bursting
                deadline = now
            latest = self.inbox.latest
            dq = self._command_vector(latest) if latest is not None else self.hold
            self.hold = dq
            obs = self.cell.step(dq)
            self.tick = obs.tick
            self._publish(obs, time.monotonic())
            deadline += period


def main(config: RobotSimConfig) -> int:
    """Run the simulated cell service until stopped (signal or the configured tick/time limit)."""
    configure_logging(config.log_level)
    with Service("robot_sim", config) as svc:
        runner = RobotSimRunner(config, svc)
        if not runner.wait_for_peers():
            return 1
        log.info("running %s at %.0f Hz, material %s, seed %d%s", config.time.mode,
                 config.time.control_rate_hz, config.robot_sim.scenario.material,
                 config.robot_sim.scenario.seed, "" if runner.cell.has_ft else ", no F/T sensor (no force/measured)")
        try:
            if config.time.mode == "lockstep":
                runner.run_lockstep()
            else:
                runner.run_realtime()
        except Exception:  # a physics failure: stop cleanly with the reason, never a hang
            log.exception("simulation failed at tick %d", runner.tick)
            return 1
        log.info("stopped at tick %d (%d lock-step misses, %d clamped, %d refused, %d late periods)",
                 runner.tick, runner.misses, runner.cell.clamped_commands, runner.refused,
                 runner.late_periods)
    return 0
