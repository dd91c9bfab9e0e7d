"""PSDRegNet: the paper's 2D CNN from a stack of PSD frames to the normal force.

The input is ``X_i`` of shape ``(F, n) = (35, 40)``: frequency bins down the rows, the last
``n`` frames along the columns, oldest first (column ``n - 1`` is the newest frame). Before the
CNN a learnable diagonal temporal mask weights the columns, ``X~ = X M`` with
``M = diag(m_1 .. m_n)`` initialised linearly from 0 to 1, so the newest frames start with the
largest weight (the label is the force at the newest frame).

Layer table of the paper (input ``1 x 35 x 40``)::

    Conv2D(16, k5, p1)  16 x 33 x 38      BatchNorm2D, ReLU
    Conv2D(32, k5, p1)  32 x 31 x 36      BatchNorm2D, ReLU
    AdaptiveAvgPool2D   32 x 4 x 4
    Flatten             512
    FC(64) + Dropout(0.3), ReLU
    FC(1)
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

#: Frequency bins and stacked frames of the paper's input.
N_BINS = 35
STACK_LEN = 40


class TemporalMask(nn.Module):
    """Learnable diagonal matrix ``M`` (n entries) applied as ``X M`` on the time axis."""

    def __init__(self, stack_len: int = STACK_LEN) -> None:
        super().__init__()
        if stack_len < 1:
            raise ValueError(f"stack_len must be >= 1, got {stack_len}")
        # diag(M) initialised linearly from 0 (oldest frame) to 1 (newest frame)
        self.weight = nn.Parameter(torch.linspace(0.0, 1.0, stack_len))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # X M with a diagonal M scales column j by m_j: a broadcast multiply, no matmul needed
        return x * self.weight

    def matrix(self) -> torch.Tensor:
        """The full ``n x n`` diagonal matrix ``M`` (for inspection)."""
        return torch.diag(self.weight.detach())


class PSDRegNet(nn.Module):
    """The paper's PSDRegNet (Table "Network architecture for PSDRegNet") with the temporal mask.

    Parameters
    ----------
    n_bins, stack_len:
        Input size ``(n_bins, stack_len)``; the paper's is 35 x 40.

    ``forward`` takes ``(B, n_bins, stack_len)`` or ``(B, 1, n_bins, stack_len)`` and returns
    ``(B,)`` z-scored force predictions.
    """

    def __init__(self, n_bins: int = N_BINS, stack_len: int = STACK_LEN) -> None:
        super().__init__()
        if n_bins < 7 or stack_len < 7:
            raise ValueError(f"input {n_bins}x{stack_len} is too small for two 5x5 convolutions "
                             "with padding 1 (need at least 7x7)")
        self.n_bins = n_bins
        self.stack_len = stack_len
        self.mask = TemporalMask(stack_len)
        self.features = nn.Sequential(
            nn.Conv2d(1, 16, kernel_size=5, padding=1),
            nn.BatchNorm2d(16),
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=5, padding=1),
            nn.BatchNorm2d(32),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d((4, 4)),
            nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(512, 64),
            nn.Dropout(0.3),
            nn.ReLU(),
            nn.Linear(64, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 3:
            x = x.unsqueeze(1)
        if x.dim() != 4 or x.shape[1:] != (1, self.n_bins, self.stack_len):
            raise ValueError(f"PSDRegNet expects (B, {self.n_bins}, {self.stack_len}) or "
                             f"(B, 1, {self.n_bins}, {self.stack_len}), got {tuple(x.shape)}")
        return self.head(self.features(self.mask(x))).squeeze(1)


class FusedPSDRegNet(nn.Module):
    """A trained :class:`PSDRegNet` rearranged for per-frame inference (same function).

    BatchNorm's running statistics are folded into the convolutions
    (``torch.nn.utils.fusion.fuse_conv_bn_eval``), the weights are channels-last (oneDNN's
    faster direct convolution on this CPU) and the forward pass is a flat sequence of
    functional calls with no module dispatch; dropout is the identity at inference. About
    25 % less time per frame at batch 1 than the eager module (docs/estimator.md). Inference
    only: it holds no gradients and has no training mode.
    """

    def __init__(self, net: PSDRegNet) -> None:
        super().__init__()
        net = copy.deepcopy(net).eval()
        f, head = net.features, net.head
        conv1, conv2 = fuse_conv_bn_eval(f[0], f[1]), fuse_conv_bn_eval(f[3], f[4])
        self.n_bins, self.stack_len = net.n_bins, net.stack_len
        for name, tensor in (("mask", net.mask.weight), ("w1", conv1.weight), ("b1", conv1.bias),
                             ("w2", conv2.weight), ("b2", conv2.bias), ("fc1_wt", head[0].weight.t()[None]),
                             ("fc1_b", head[0].bias), ("fc2_wt", head[3].weight.t()[None]), ("fc2_b", head[3].bias)):
            t = tensor.detach().clone()
            if t.dim() == 4:
                t = t.contiguous(memory_format=torch.channels_last)
            self.register_buffer(name, t.contiguous() if t.dim() == 3 else t)
        self.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 1, n_bins, stack_len)`` -> ``(B,)`` z-scored force predictions.

        Each sample's result does not depend on the batch it is in (bit for bit): oneDNN's
        convolutions run each sample alike, and the two fully connected layers are one
        matrix-vector product per sample (``baddbmm``), where ``F.linear``'s GEMM would block
        the rows of a batch differently from a single row. So a multi-cell batch gives each
        cell exactly what its own frame alone gives (docs/estimator.md, "Many cells").
        """
        y = F.relu(_rowwise_linear(self.features(x), self.fc1_wt, self.fc1_b))
        return _rowwise_linear(y, self.fc2_wt, self.fc2_b).reshape(-1)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 1, n_bins, stack_len)`` -> ``(B, 512)``: the input of the fully connected head
        (mask, both convolutions, pooling), what ``PSDRegNet.features(mask(x))`` gives."""
        y = F.relu(F.conv2d(x * self.mask, self.w1, self.b1, padding=1))
        y = F.relu(F.conv2d(y, self.w2, self.b2, padding=1))
        return F.adaptive_avg_pool2d(y, (4, 4)).flatten(1)


def _rowwise_linear(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x @ weight_t + bias`` as one product per row (``(B, I)``, ``(1, I, O)`` -> ``(B, O)``)."""
    return torch.baddbmm(bias, x.unsqueeze(1), weight_t.expand(x.shape[0], -1, -1)).squeeze(1)


def layer_output_shapes(net: PSDRegNet) -> list[tuple[str, tuple[int, ...]]]:
    """Each layer's name and per-sample output shape, in the order of the paper's table."""
    shapes: list[tuple[str, tuple[int, ...]]] = []
    x = torch.zeros(1, 1, net.n_bins, net.stack_len)
    shapes.append(("Input", tuple(x.shape[1:])))
    was_training = net.training
    net.eval()
    with torch.no_grad():
        x = net.mask(x)
        for layer in list(net.features) + list(net.head):
            x = layer(x)
            shapes.append((type(layer).__name__, tuple(x.shape[1:])))
    net.train(was_training)
    return shapes
