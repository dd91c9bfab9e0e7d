"""Controller settings are validated at load, like ros2_controllers' per-axis parameters."""

from __future__ import annotations

import pytest

from afrg_controller.config import ControllerConfig
from afrg_shared.config import ConfigError, load_config


def test_defaults_load_with_a_7_newton_force_limit():
    config = load_config(ControllerConfig, env={})
    assert config.controller.force_limit_n == 7.0
    assert len(config.controller.admittance_damping_n_s_m) == 3


@pytest.mark.parametrize("override, names", [
    ("controller.admittance_mass_kg=[1.0, 2.0]", "admittance_mass_kg"),
    ("controller.position_kp_1_s=[1.0, 2.0, 3.0, 4.0]", "position_kp_1_s"),
    ("controller.admittance_damping_n_s_m=[100.0, -1.0, 100.0]", "admittance_damping_n_s_m"),
    ("controller.admittance_stiffness_n_m=[0.0, 0.0, -5.0]", "admittance_stiffness_n_m"),
    ("controller.target_force_n=-1.0", "target_force_n"),
    ("controller.feedback=\"microphone\"", "feedback"),
    ("controller.contact_threshold_n=4.0", "contact_threshold_n"),
])
def test_bad_per_axis_vectors_and_values_fail_naming_the_field(override, names):
    overrides = [override]
    if "contact_threshold_n" in override:
        overrides.append("controller.force_limit_n=3.0")
    with pytest.raises(ConfigError, match=names):
        load_config(ControllerConfig, overrides=overrides, env={})


def test_feedback_source_picks_the_estimator_name():
    config = load_config(ControllerConfig, overrides=['controller.feedback="baseline"'], env={})
    assert config.controller.feedback_estimator == "baseline"
    config = load_config(ControllerConfig, overrides=['controller.feedback="ft"'], env={})
    assert config.controller.feedback_estimator is None
