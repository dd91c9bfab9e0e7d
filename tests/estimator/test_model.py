"""PSDRegNet matches the paper's layer table and its temporal mask."""

from __future__ import annotations

import pytest
import torch

from afrg_estimator.model import PSDRegNet, TemporalMask, layer_output_shapes

PAPER_TABLE = [
    ("Input", (1, 35, 40)),
    ("Conv2d", (16, 33, 38)),
    ("BatchNorm2d", (16, 33, 38)),
    ("ReLU", (16, 33, 38)),
    ("Conv2d", (32, 31, 36)),
    ("BatchNorm2d", (32, 31, 36)),
    ("ReLU", (32, 31, 36)),
    ("AdaptiveAvgPool2d", (32, 4, 4)),
    ("Flatten", (512,)),
    ("Linear", (64,)),
    ("Dropout", (64,)),
    ("ReLU", (64,)),
    ("Linear", (1,)),
]


def test_layer_output_sizes_match_the_paper_table():
    assert layer_output_shapes(PSDRegNet()) == PAPER_TABLE


def test_layers_have_the_paper_hyperparameters():
    net = PSDRegNet()
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.padding) for c in convs] == \
        [(1, 16, (5, 5), (1, 1)), (16, 32, (5, 5), (1, 1))]
    drop = [m for m in net.head if isinstance(m, torch.nn.Dropout)]
    assert len(drop) == 1 and drop[0].p == pytest.approx(0.3)


def test_mask_is_initialised_linearly_from_zero_to_one_and_learnable():
    mask = PSDRegNet().mask
    w = mask.weight.detach()
    assert w.shape == (40,)
    assert w[0].item() == 0.0 and w[-1].item() == pytest.approx(1.0)
    steps = w[1:] - w[:-1]
    assert torch.allclose(steps, torch.full_like(steps, 1.0 / 39), atol=1e-6)
    assert mask.weight.requires_grad


def test_mask_multiplies_the_stack_by_a_diagonal_matrix():
    mask = TemporalMask(40)
    with torch.no_grad():
        mask.weight.copy_(torch.rand(40))
    x = torch.rand(3, 35, 40)
    assert torch.allclose(mask(x), x @ mask.matrix(), atol=1e-6)


def test_mask_receives_gradients_through_the_network():
    net = PSDRegNet()
    net(torch.rand(4, 35, 40)).sum().backward()
    assert net.mask.weight.grad is not None and net.mask.weight.grad.abs().sum() > 0


def test_forward_returns_one_value_per_stack_and_rejects_wrong_shapes():
    net = PSDRegNet().eval()
    assert net(torch.rand(5, 35, 40)).shape == (5,)
    assert net(torch.rand(2, 1, 35, 40)).shape == (2,)
    with pytest.raises(ValueError, match="35, 40"):
        net(torch.rand(2, 40, 35))
