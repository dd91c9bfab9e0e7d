"""Training: the paper's settings, z-scored labels, determinism, and a model that learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from afrg_estimator.stacks import build_stacks
from afrg_estimator.synthetic import synth_trials
from afrg_estimator.train import TrainSettings, split_indices, train_psdregnet


def test_defaults_are_the_paper_settings():
    s = TrainSettings()
    assert (s.epochs, s.batch_size, s.learning_rate, s.weight_decay, s.val_fraction) == (5, 64, 1e-4, 1e-4, 0.2)
    assert (s.scheduler_factor, s.scheduler_patience) == (0.5, 5)


def test_split_is_80_20_disjoint_and_trial_split_holds_out_whole_trials():
    stacks = build_stacks(synth_trials(5, 140, seed=0))
    tr, va = split_indices(stacks, TrainSettings(), np.random.default_rng(0))
    assert len(set(tr) & set(va)) == 0 and len(tr) + len(va) == len(stacks)
    assert len(va) == round(0.2 * len(stacks))
    tr, va = split_indices(stacks, TrainSettings(split="trial"), np.random.default_rng(0))
    assert not set(stacks.trial_of_stack[tr]) & set(stacks.trial_of_stack[va])


def test_training_is_deterministic_for_a_seed_and_labels_are_z_scored():
    stacks = build_stacks(synth_trials(2, 140, seed=1))
    settings = TrainSettings(epochs=1, intra_op_threads=1, seed=5)
    a = train_psdregnet(stacks, settings, progress=False)
    b = train_psdregnet(stacks, settings, progress=False)
    c = train_psdregnet(stacks, dataclasses.replace(settings, seed=6), progress=False)
    for (name, wa), wb in zip(a.net.state_dict().items(), b.net.state_dict().values()):
        assert torch.equal(wa, wb), name
    assert not torch.equal(a.net.mask.weight, c.net.mask.weight)
    assert a.label_mean_n == pytest.approx(float(stacks.labels_n[a.train_index].astype(float).mean()))
    assert a.label_std_n == pytest.approx(float(stacks.labels_n[a.train_index].astype(float).std()))
    assert a.history[0].train_loss == b.history[0].train_loss


def test_learning_rate_follows_reduce_on_plateau_of_the_validation_loss():
    stacks = build_stacks(synth_trials(2, 80, seed=2))
    stacks.labels_n[:] = np.random.default_rng(0).normal(3.0, 1.0, len(stacks))  # noise: val loss stalls
    settings = TrainSettings(epochs=6, scheduler_patience=1, learning_rate=1e-2, intra_op_threads=1)
    res = train_psdregnet(stacks, settings, progress=False)
    # replay the recorded validation losses through the paper's scheduler
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=settings.learning_rate)
    ref = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1)
    expected = []
    for h in res.history:
        ref.step(h.val_loss)
        expected.append(opt.param_groups[0]["lr"])
    assert [h.learning_rate for h in res.history] == expected


def test_training_learns_force_from_synthetic_frames():
    stacks = build_stacks(synth_trials(4, 260, seed=3, targets_n=(2.0, 4.0)))
    res = train_psdregnet(stacks, TrainSettings(epochs=5, learning_rate=1e-3, intra_op_threads=2), progress=False)
    held = build_stacks(synth_trials(4, 200, seed=11, targets_n=(2.0, 4.0)))  # new trials
    with torch.no_grad():
        pred = res.net(torch.from_numpy(held.X)).numpy() * res.label_std_n + res.label_mean_n
    rmse = float(np.sqrt(np.mean((pred - held.labels_n) ** 2)))
    assert res.history[-1].val_loss < res.history[0].val_loss
    assert rmse < 0.35 * held.labels_n.std()
