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

import torch
from torch import nn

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
