"""The blending network of SOLVEPERCEPTION (paper appendix E, Figure 9).

Four 2-D convolutions, ReLU after the first three, then a sigmoid: from the *disparity* image
(observed − model labels, values in {−1, 0, 1}) it computes a blending value in (0, 1) per pixel that
mixes the observed and the disparity distance-field gradients (``b·G_obs + (1 − b)·G_disp``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spnets_gym.config import require_integers

__all__ = ["BlendNet"]


class BlendNet(nn.Module):
    """``(B, 1, H, W)`` disparity → ``(B, 1, H, W)`` blending values in (0, 1) (same size: "same" padding).

    Args:
        channels: feature channels of the three hidden convolutions.
        kernel_size: odd kernel size of every convolution [px].
    """

    def __init__(self, channels: int = 8, kernel_size: int = 3) -> None:
        super().__init__()
        self.channels = channels
        self.kernel_size = kernel_size
        require_integers(self, ("channels", "kernel_size"), minimum=1)
        if kernel_size % 2 == 0:
            raise ValueError(f"BlendNet.kernel_size must be an odd integer >= 1, got {kernel_size!r}")
        pad = kernel_size // 2
        sizes = [1, channels, channels, channels, 1]
        self.convs = nn.ModuleList(nn.Conv2d(a, b, kernel_size, padding=pad) for a, b in zip(sizes, sizes[1:]))

    def forward(self, disparity: Tensor) -> Tensor:
        if disparity.ndim != 4 or disparity.shape[1] != 1:
            raise ValueError(f"disparity: expected (B, 1, H, W), got {tuple(disparity.shape)}")
        x = disparity
        for k, conv in enumerate(self.convs):
            x = conv(x)
            if k < len(self.convs) - 1:
                x = torch.relu(x)
        return torch.sigmoid(x)
