"""Fourier positional encoding of the FluidNeRF baseline (Kelly & Thurow).

enc(x) = [x, sin(2^k·π·x), cos(2^k·π·x)] for k = 0 … K − 1 and each of the
three coordinates of x ∈ [0, 1]³, K = 12 by default (docs/architecture.md §5): 3 + 6K
features.

References
----------
B. Mildenhall et al., "NeRF: representing scenes as neural radiance fields
for view synthesis", ECCV 2020. D. Kelly, B. Thurow, "Investigation of a
neural radiance field (NeRF) for tomographic reconstruction of 3D flow
fields" (FluidNeRF).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class FourierEncoding(nn.Module):
    """Points (N, 3) in [0, 1]³ → (N, 3 + 6·frequencies) sinusoidal features."""

    def __init__(self, frequencies: int = 12) -> None:
        super().__init__()
        self.frequencies = frequencies
        scales = math.pi * 2.0 ** torch.arange(frequencies, dtype=torch.float32)
        self.register_buffer("scales", scales, persistent=False)

    @property
    def n_output_dims(self) -> int:
        return 3 + 6 * self.frequencies

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # (N, 3K): the K frequencies of x, then of y, then of z.
        phase = (points[:, :, None] * self.scales).reshape(points.shape[0], -1)
        return torch.cat([points, torch.sin(phase), torch.cos(phase)], dim=-1)
