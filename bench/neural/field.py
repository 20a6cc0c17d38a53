"""The FluidNeRF scalar field E(x, y, z, t): encoding, ReLU MLP, non-negative output.

Points in µm are normalised to [0, 1]³ over the measurement box and encoded
(hash grid or Fourier features); the normalised time t ∈ [0, 1] is
concatenated to the encoded features without encoding (thesis §3.1.2). The
MLP has ``depth`` hidden ReLU layers of ``width`` neurons and one output.

The output activation is softplus, not ReLU: the tagged field is zero almost
everywhere, so the optimiser drives the output pre-activation negative over
most of the box; behind a ReLU those samples get no gradient at all, so a
region that is wrongly dark can never recover, and a network whose output
goes negative everywhere stops training. Softplus is positive, approaches 0
smoothly and keeps a gradient everywhere.

E is returned per µm of depth in units of the normalised image intensity:
``softplus(mlp)/box_depth_um``, so that a ray through the whole box renders
values of order one when the MLP output is of order one.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F


CPU_ACTIVATION_BYTES = 8 << 20


def mlp(n_inputs: int, depth: int, width: int) -> nn.Sequential:
    """``depth`` hidden Linear+ReLU layers of ``width`` neurons and a linear output."""
    layers: list[nn.Module] = []
    size = n_inputs
    for _ in range(depth):
        layers += [nn.Linear(size, width), nn.ReLU()]
        size = width
    layers.append(nn.Linear(size, 1))
    return nn.Sequential(*layers)


class NeuralField(nn.Module):
    """E(points_um, t) ≥ 0 per µm of depth, for points (N, 3) in µm and normalised times t (N,)."""

    def __init__(self, encoding: nn.Module, depth: int, width: int, bounds_um: tuple[tuple[float, float], ...]) -> None:
        super().__init__()
        self.encoding = encoding
        self.width = width
        self.network = mlp(encoding.n_output_dims + 1, depth, width)
        lo = torch.tensor([b[0] for b in bounds_um], dtype=torch.float32)
        hi = torch.tensor([b[1] for b in bounds_um], dtype=torch.float32)
        self.register_buffer("lo_um", lo, persistent=False)
        self.register_buffer("size_um", hi - lo, persistent=False)

    @torch.no_grad()
    def set_output_level(self, level: float) -> None:
        """Set the output bias so that the untrained field renders about ``level`` along a full ray.

        A full-depth ray renders softplus(bias) when the other output terms are
        small, so bias = softplus⁻¹(level). Started at the default bias 0 the
        field renders 0.69 everywhere, 20 to 30 times the mean of a sparse
        beamlet image; the first large steps then drive every output deep
        into softplus's flat tail, where training stalls (measured: projection
        SSIM stuck near 0.01 at lr 1e-2 instead of 0.98 after 200 iterations).
        """
        level = max(float(level), 1e-6)
        self.network[-1].bias.fill_(level + math.log(-math.expm1(-level)))

    def normalise(self, points_um: torch.Tensor) -> torch.Tensor:
        """Points in µm → [0, 1]³ over the box (clamped: samples lie inside up to rounding)."""
        return ((points_um - self.lo_um) / self.size_um).clamp(0.0, 1.0)

    def forward(self, points_um: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        features = self.encoding(self.normalise(points_um))
        hidden = torch.cat([features, t[:, None].to(features.dtype)], dim=-1)
        return F.softplus(self.run_network(hidden)[:, 0]) / self.size_um[2]

    def run_network(self, hidden: torch.Tensor) -> torch.Tensor:
        """The MLP on encoded inputs (N, n_inputs) → (N, 1)."""
        if hidden.device.type != "cpu":
            return self.network(hidden)
        # Activations of at most 8 MiB per layer: glibc serves larger blocks by mmap and
        # page-faults them in on every call (2× slower MLP at 131 072 × 64, measured).
        chunk = max(1024, CPU_ACTIVATION_BYTES // (4 * self.width))
        return torch.cat([self.network(part) for part in hidden.split(chunk)])


def seeded_field(
    make_encoding: Callable[[], nn.Module], depth: int, width: int, bounds_um: tuple[tuple[float, float], ...],
    seed: int,
) -> NeuralField:
    """A :class:`NeuralField` whose initial weights depend on ``seed`` alone (global RNG untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return NeuralField(make_encoding(), depth, width, bounds_um)
