"""Fixtures of the estimator tests: synthetic frame trials and small model files."""

from __future__ import annotations

import pytest

ENCODER = {"sample_rate_hz": 96000, "window_s": 0.1, "control_rate_hz": 100.0, "f_start_hz": 250.0, "n_bins": 35}


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture
def encoder_dict() -> dict:
    return dict(ENCODER)


@pytest.fixture
def random_model_file(tmp_path):
    """A randomly initialised PSDRegNet saved as a model file (with a fitted baseline)."""
    import numpy as np
    import torch

    from afrg_estimator.baseline import FrequencyForceCurve, PeakTrackerParams, PeakTrackingEstimator
    from afrg_estimator.model import PSDRegNet
    from afrg_estimator.modelfile import save_model

    torch.manual_seed(1)
    net = PSDRegNet()
    base = PeakTrackingEstimator(PeakTrackerParams(250.0, 10.0),
                                 FrequencyForceCurve(np.array([300.0, 550.0]), np.array([7.0, 0.0])))
    return save_model(tmp_path / "random.pt", net, label_mean_n=3.0, label_std_n=1.5, encoder_settings=ENCODER,
                      baseline=base.to_dict(), metadata={"seed": 1, "note": "random init"})
