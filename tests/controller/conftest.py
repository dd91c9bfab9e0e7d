"""Fixtures of the controller tests: a controller core and the kinematic spring-contact plant."""

from __future__ import annotations

import numpy as np
import pytest

from afrg_controller.config import ControllerSettings
from afrg_controller.controller import Controller
from afrg_controller.harness import ClosedLoop
from afrg_controller.plant import SpringContactPlant
from afrg_shared.messages import JobRequest


def job(action: str = "start", **fields) -> JobRequest:
    return JobRequest(seq=0, t=0.0, action=action, **fields)


@pytest.fixture
def make_request():
    return job


@pytest.fixture
def plant_loop():
    """``plant_loop(**plant_kwargs, settings=...)`` -> ClosedLoop on the spring-contact plant."""

    def make(settings: ControllerSettings | None = None, rate_hz: float = 100.0, **plant_kwargs) -> ClosedLoop:
        controller = Controller(settings or ControllerSettings(), rate_hz)
        plant = SpringContactPlant(control_rate_hz=rate_hz, substeps=plant_kwargs.pop("substeps", 4),
                                   **plant_kwargs)
        return ClosedLoop(controller, plant)

    return make


def phases_index(trace, phase: str) -> int:
    """First index of ``phase`` in a trace (raises if never reached)."""
    return trace.phase.index(phase)


@pytest.fixture
def first_index():
    return phases_index


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def make_sim_cell(material: str = "aa6061", seed: int = 3, rate_hz: float = 100.0, **scenario_fields):
    from afrg_robot_sim.cell import Scenario, SimulatedCell

    return SimulatedCell(Scenario(material=material, seed=seed, **scenario_fields), control_rate_hz=rate_hz)


@pytest.fixture(params=["plant", "sim"])
def any_loop(request):
    """A ClosedLoop on the spring-contact plant and on the MuJoCo simulator core."""

    def make(settings: ControllerSettings | None = None, rate_hz: float = 100.0) -> ClosedLoop:
        controller = Controller(settings or ControllerSettings(), rate_hz)
        if request.param == "plant":
            cell = SpringContactPlant(control_rate_hz=rate_hz, substeps=4)
        else:
            cell = make_sim_cell(rate_hz=rate_hz)
        return ClosedLoop(controller, cell)

    make.kind = request.param
    return make


@pytest.fixture
def sim_loop():
    def make(settings: ControllerSettings | None = None, rate_hz: float = 100.0, **scenario) -> ClosedLoop:
        return ClosedLoop(Controller(settings or ControllerSettings(), rate_hz), make_sim_cell(rate_hz=rate_hz, **scenario))

    return make
