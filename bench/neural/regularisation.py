"""A total-variation term in the neural fields' loss, against fitting the camera noise (issue 18, part 2).

The data term alone fits whatever the pixels hold, noise included. R²-Gaussian
(Zha et al. 2024) adds the total variation of the field on random cubes of the
volume, weight 0.05 in its units. Here each iteration draws :data:`CUBES` cubes
of :data:`CUBE_SIDE`³ points at the eval grid's pitch, at random positions in
the box and at a random instant of the recording, and adds ``weight`` × the
mean absolute difference of E between neighbouring points along x, y and z
(anisotropic TV, in the units of the normalised images the field fits). Its
cost is 4 × 8³ = 2048 extra points per iteration, against 18 000 samples of
the quick recipe's rays.
"""

from __future__ import annotations

import torch
from torch import nn

CUBE_SIDE = 8  # points per side of a cube
CUBES = 4  # cubes per iteration


class TotalVariation:
    """``weight`` × the mean absolute neighbour difference of a field on random cubes (module docstring)."""

    def __init__(self, weight: float, bounds_um: tuple[tuple[float, float], ...], pitch_um: tuple[float, float, float],
                 times: torch.Tensor) -> None:
        device = times.device
        self.weight = weight
        self.low = torch.tensor([lo for lo, _ in bounds_um], dtype=torch.float32, device=device)
        self.pitch = torch.tensor(pitch_um, dtype=torch.float32, device=device)
        span = torch.tensor([hi - lo for lo, hi in bounds_um], dtype=torch.float32, device=device)
        self.room = (span - (CUBE_SIDE - 1) * self.pitch).clamp(min=0.0)  # where a cube's corner may lie
        self.times = times
        steps = torch.arange(CUBE_SIDE, dtype=torch.float32, device=device)
        grid = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), dim=-1)  # (s, s, s, xyz)
        self.offsets = grid * self.pitch

    def __call__(self, field: nn.Module, generator: torch.Generator) -> torch.Tensor:
        device = self.times.device
        corners = self.low + self.room * torch.rand((CUBES, 3), generator=generator).to(device)
        instants = torch.randint(len(self.times), (CUBES,), generator=generator).to(device)
        points = corners[:, None, None, None, :] + self.offsets  # (cubes, s, s, s, xyz) µm
        t = self.times[instants][:, None, None, None].expand(points.shape[:-1])
        e = field(points.reshape(-1, 3), t.reshape(-1)).reshape(points.shape[:-1])
        tv = ((e[:, 1:] - e[:, :-1]).abs().mean() + (e[:, :, 1:] - e[:, :, :-1]).abs().mean()
              + (e[:, :, :, 1:] - e[:, :, :, :-1]).abs().mean())
        return self.weight * tv
