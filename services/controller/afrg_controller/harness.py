"""In-process closed loop: the controller core against a cell (simulator or test plant).

``cell`` is anything with ``reset()`` and ``step(dq)`` returning observations with ``tick``,
``t``, ``robot_state``, ``wrench`` and ``truth.fn_true_n`` — e.g.
:class:`afrg_robot_sim.cell.SimulatedCell` or :class:`afrg_controller.plant.SpringContactPlant`.
Feedback is the measured wrench by default (``wrench`` None: a cell without F/T sensor, no
measured force is delivered and the trace's ``measured_n`` is NaN); pass ``feedback`` to close
the loop on anything else (an estimator core, a corrupted signal); a feedback value with ``force_n`` and
``valid`` (an estimator core's ``Estimate``) is delivered with its validity, as the controller
service passes a ``ForceEstimate``'s. ``deliver`` lets a test drop or corrupt inputs per
tick to exercise the safety layer exactly as lost messages would. The arm's own force estimate
(``obs.arm_wrench``, when the cell has one) is delivered too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from afrg_shared.messages import JobRequest, JobStatus

from .controller import Controller


@dataclass
class Delivery:
    """What reaches the controller at one tick (None: the message is lost)."""

    robot_state: bool = True
    feedback_n: float | None = None
    measured_n: float | None = None
    feedback_valid: bool = True  # False: an invalid estimate arrived (the controller rejects it)
    arm_n: float | None = None  # the arm's own normal force estimate (None: none arrived)


@dataclass
class Trace:
    t_s: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    fn_true_n: list = field(default_factory=list)
    measured_n: list = field(default_factory=list)
    tcp_pos_m: list = field(default_factory=list)
    tcp_vel_cmd_m_s: list = field(default_factory=list)
    ref_pos_m: list = field(default_factory=list)
    dq_cmd_rad_s: list = field(default_factory=list)
    events: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(getattr(self, name)) for name in
                ("t_s", "phase", "fn_true_n", "measured_n", "tcp_pos_m", "tcp_vel_cmd_m_s", "ref_pos_m",
                              "dq_cmd_rad_s")}


def _arm(obs) -> float | None:
    """The arm's normal force estimate of an observation (``ArmWrench``); None from a cell without one."""
    arm = getattr(obs, "arm_wrench", None)
    return None if arm is None else arm.normal_force_n


def _measured(obs) -> float | None:
    """The F/T normal force of an observation; None from a cell without F/T sensor."""
    wrench = obs.wrench
    return None if wrench is None else wrench.normal_force_n


class ClosedLoop:
    """Step a :class:`Controller` and a cell in lock-step, recording a :class:`Trace`."""

    def __init__(self, controller: Controller, cell, *,
                 feedback: Callable[[object], float | None] | None = None) -> None:
        self.controller = controller
        self.cell = cell
        self.feedback = feedback or _measured
        self.trace = Trace()
        self.obs = cell.reset()
        self.last_obs = self.obs
        self._deliver(self.obs, None)

    def _deliver(self, obs, deliver: Callable[[object], Delivery] | None) -> None:
        value = self.feedback(obs)
        if value is not None and hasattr(value, "valid") and hasattr(value, "force_n"):
            d = Delivery(True, float(value.force_n), _measured(obs), bool(value.valid), _arm(obs))
        else:
            d = Delivery(True, value, _measured(obs), arm_n=_arm(obs))
        if deliver is not None:
            d = deliver(obs, d)
        if d.robot_state:
            self.controller.update_robot_state(obs.t, obs.robot_state.q_rad, obs.robot_state.dq_rad_s)
        if d.feedback_n is not None:
            self.controller.update_feedback(obs.t, d.feedback_n, d.feedback_valid)
        if d.measured_n is not None:
            self.controller.update_measured_force(obs.t, d.measured_n)
        if d.arm_n is not None:
            self.controller.update_arm_force(obs.t, d.arm_n)

    def request(self, request: JobRequest) -> JobStatus:
        return self.controller.handle_request(request, self.obs.t)

    def run(self, max_ticks: int, *, until: Callable[["ClosedLoop"], bool] | None = None,
            deliver: Callable[[object, Delivery], Delivery] | None = None) -> Trace:
        """Run up to ``max_ticks`` periods (or until ``until(self)`` or the job ends)."""
        tr = self.trace
        for _ in range(max_ticks):
            obs = self.obs
            out = self.controller.step(obs.t)
            tr.events.extend(self.controller.drain_events())
            tr.t_s.append(obs.t)
            tr.phase.append(out.phase)
            tr.fn_true_n.append(obs.truth.fn_true_n)
            measured = _measured(obs)
            tr.measured_n.append(math.nan if measured is None else measured)
            tr.tcp_pos_m.append(np.array(obs.robot_state.tcp_pos_m))
            tr.tcp_vel_cmd_m_s.append(np.array(out.tcp_velocity_m_s))
            tr.ref_pos_m.append(np.full(3, np.nan) if out.ref_pos_m is None else out.ref_pos_m)
            tr.dq_cmd_rad_s.append(np.array(out.dq_rad_s))
            self.last_obs = obs
            self.obs = self.cell.step(out.dq_rad_s)
            self._deliver(self.obs, deliver)
            if until is not None and until(self):
                break
            if until is None and not self.controller.busy:
                break
        return tr

    def final_status(self) -> JobStatus | None:
        for event in reversed(self.trace.events):
            if event.state in ("done", "failed", "stopped", "refused"):
                return event
        return None
