"""The model file round-trips, refuses other encoder settings by name, and never runs code."""

from __future__ import annotations

import pickle

import pytest
import torch

from afrg_estimator.model import PSDRegNet
from afrg_estimator.modelfile import ModelFileError, load_model, save_model


def test_round_trip_keeps_weights_labels_settings_and_metadata(tmp_path, encoder_dict):
    torch.manual_seed(3)
    net = PSDRegNet().eval()
    meta = {"seed": 3, "dataset_fingerprint": "abc", "final_train_loss": 0.1, "final_val_loss": 0.2,
            "versions": {"torch": torch.__version__}}
    path = save_model(tmp_path / "m.pt", net, label_mean_n=3.2, label_std_n=1.1, encoder_settings=encoder_dict,
                      metadata=meta)
    bundle = load_model(path, running_encoder_settings=encoder_dict)
    x = torch.rand(4, 35, 40)
    with torch.no_grad():
        assert torch.equal(bundle.net(x), net(x))
    assert (bundle.label_mean_n, bundle.label_std_n) == (3.2, 1.1)
    assert bundle.encoder_settings == encoder_dict
    assert bundle.metadata == meta
    assert bundle.stack_len == 40 and bundle.n_bins == 35
    assert not bundle.net.training


def test_loading_with_other_encoder_settings_names_each_differing_field(tmp_path, encoder_dict):
    path = save_model(tmp_path / "m.pt", PSDRegNet(), label_mean_n=0.0, label_std_n=1.0,
                      encoder_settings=encoder_dict)
    running = dict(encoder_dict, window_s=0.05, n_bins=70)
    with pytest.raises(ModelFileError) as err:
        load_model(path, running_encoder_settings=running)
    text = str(err.value)
    assert "window_s" in text and "n_bins" in text
    assert "f_start_hz" not in text and "sample_rate_hz" not in text


def test_encoder_settings_objects_are_compared_through_to_dict(tmp_path):
    enc_mod = pytest.importorskip("afrg_audio.encoder")
    trained = enc_mod.EncoderSettings()
    path = save_model(tmp_path / "m.pt", PSDRegNet(), label_mean_n=0.0, label_std_n=1.0, encoder_settings=trained)
    assert load_model(path, running_encoder_settings=enc_mod.EncoderSettings()).encoder_settings == trained.to_dict()
    with pytest.raises(ModelFileError, match="control_rate_hz"):
        load_model(path, running_encoder_settings=enc_mod.EncoderSettings(control_rate_hz=125.0))


class _Payload:
    """Unpickling this calls ``marker.touch()``: what a malicious model file would do."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import pathlib

        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def test_a_model_file_with_pickled_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "code-ran"
    evil = tmp_path / "evil.pt"
    torch.save({"format": "afrg-estimator-model", "payload": _Payload(str(marker))}, evil)
    with pytest.raises(ModelFileError, match="safely"):
        load_model(evil)
    assert not marker.exists()
    pickle.loads(pickle.dumps(_Payload(str(marker))))  # the payload is real: plain pickle runs it
    assert marker.exists()


def test_missing_or_foreign_files_give_clear_errors(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "nope.pt")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ModelFileError, match="not an AFRG"):
        load_model(other)
