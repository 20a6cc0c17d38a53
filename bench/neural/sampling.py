"""Where neural training looks: rays drawn by pixel intensity, depths where the field can be non-zero.

The beamlets fill about 2 % of the volume and a small share of the pixels,
yet uniform sampling spends every ray and every sample alike. Both samplers
here keep the training objective unchanged (unbiased estimates):

* :class:`RaySampler` draws (instant, pixel) pairs with probability
  p ∝ f/N + (1 − f)·I/ΣI (a uniform floor f) and weights each squared error
  by 1/(N·p), so the weighted mean is an unbiased estimate of the mean over
  all pixels (importance sampling of the loss).
* :class:`DepthProposal` is an occupancy grid from the images alone (no
  truth): a coarse voxel is occupied when every view sees light at its
  projection (the multiplicative line-of-sight idea of MART's MLOS start),
  dilated by one voxel. Along each ray, depths are drawn from the
  piecewise-constant density q(z) ∝ floor + occupancy, stratified in the
  cumulative distribution, and each sample carries the weight 1/(S·q(z)):
  Σ E(z_k)/(S·q(z_k)) is an unbiased estimate of ∫E dz whatever the grid
  says, because q > 0 everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import binary_dilation

from bench.core.geometry import FIMicGeometry
from bench.core.problem import EvalGrid

OCCUPANCY_SIDE = 64  # coarse occupancy voxels per axis
OCCUPANCY_LEVEL = 0.05  # a view "sees light" above this fraction of its brightest pixel
DEPTH_FLOOR = 0.1  # proposal density of an empty bin relative to an occupied one
DEPTH_BINS = 64  # piecewise-constant bins of the proposal along each ray


@dataclass
class RaySampler:
    """Draws (instant, pixel) pairs; ``cdf`` runs over all pairs, instant-major."""

    cdf: torch.Tensor
    probability: torch.Tensor
    n_pixels: int

    @classmethod
    def by_intensity(cls, targets: torch.Tensor, train_pixels: torch.Tensor, uniform_fraction: float) -> "RaySampler":
        """p ∝ f/N + (1 − f)·I/ΣI over the training pixels of every instant (``targets`` (instants, pixels))."""
        values = targets[:, train_pixels].clamp(min=0).reshape(-1).double()
        n = values.numel()
        total = float(values.sum())
        share = values / total if total > 0 else torch.full_like(values, 1.0 / n)
        probability = uniform_fraction / n + (1.0 - uniform_fraction) * share
        probability = probability / probability.sum()
        return cls(torch.cumsum(probability, 0), probability.float(), int(train_pixels.numel()))

    def draw(self, train_pixels: torch.Tensor, rays: int, generator: torch.Generator
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Instants (R,), pixels (R,) and loss weights 1/(N·p) (R,) of ``rays`` draws."""
        u = torch.rand(rays, generator=generator, dtype=torch.float64).to(self.cdf.device)
        index = torch.searchsorted(self.cdf, u * self.cdf[-1]).clamp(max=self.cdf.numel() - 1)
        instants = torch.div(index, self.n_pixels, rounding_mode="floor")
        pixels = train_pixels[index % self.n_pixels]
        weights = 1.0 / (self.probability.numel() * self.probability[index])
        return instants, pixels, weights


def occupancy_from_images(geometry: FIMicGeometry, images: np.ndarray, bounds_um: tuple[tuple[float, float], ...],
                          side: int = OCCUPANCY_SIDE, level: float = OCCUPANCY_LEVEL) -> np.ndarray:
    """Coarse voxels (side³, [z, y, x]) that every view sees lit at some instant, dilated by one voxel.

    ``images`` is (instants, views, h, w) in ``geometry.used_views`` order.
    """
    grid = EvalGrid((side, side, side), bounds_um)
    points = grid.points_um().reshape(-1, 3)
    occupied = np.zeros(len(points), dtype=bool)
    h, w = images.shape[2:]
    for instant in range(images.shape[0]):
        lit = np.ones(len(points), dtype=bool)
        for n, view in enumerate(geometry.used_views):
            image = images[instant, n]
            peak = float(image.max())
            u, v = geometry.project(points, view)
            ou, ov = geometry.ei_origin(view)
            col, row = np.rint(u - ou).astype(int), np.rint(v - ov).astype(int)
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            seen = np.zeros(len(points), dtype=bool)
            seen[inside] = image[row[inside], col[inside]] > level * peak if peak > 0 else False
            lit &= seen
        occupied |= lit
    return binary_dilation(occupied.reshape(grid.shape), iterations=1)


@dataclass
class DepthProposal:
    """Occupancy (nz, ny, nx) float over the box ``bounds_um``: the depth proposal along rays."""

    occupancy: torch.Tensor
    bounds_um: tuple[tuple[float, float], ...]

    def _lookup(self, points: torch.Tensor) -> torch.Tensor:
        """Nearest-voxel occupancy of points (..., 3) µm (0 outside the box)."""
        index = []
        inside = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
        for axis, n in zip((2, 1, 0), self.occupancy.shape):
            lo, hi = self.bounds_um[axis]
            i = torch.floor((points[..., axis] - lo) / (hi - lo) * n).long()
            inside &= (i >= 0) & (i < n)
            index.append(i.clamp(0, n - 1))
        return torch.where(inside, self.occupancy[index[0], index[1], index[2]], 0.0)

    def ray_occupancy(self, x0: torch.Tensor, y0: torch.Tensor, a_x: torch.Tensor, a_y: torch.Tensor,
                      z_near: torch.Tensor, z_far: torch.Tensor) -> torch.Tensor:
        """Occupancy (R, DEPTH_BINS) at the centres of each ray's depth bins."""
        width = ((z_far - z_near) / DEPTH_BINS)[:, None]
        centres = z_near[:, None] + (torch.arange(DEPTH_BINS, device=z_near.device) + 0.5) * width
        points = torch.stack([x0[:, None] - a_x[:, None] * centres, y0[:, None] - a_y[:, None] * centres,
                              centres], dim=-1)
        return self._lookup(points)

    def sample(self, x0: torch.Tensor, y0: torch.Tensor, a_x: torch.Tensor, a_y: torch.Tensor,
               z_near: torch.Tensor, z_far: torch.Tensor, samples: int, generator: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Depths (R, S) drawn from q(z) ∝ floor + occupancy along each ray, and their weights 1/(S·q) in µm."""
        return proposal_depths(self.ray_occupancy(x0, y0, a_x, a_y, z_near, z_far), z_near, z_far, samples,
                               generator)


def proposal_depths(occupancy: torch.Tensor, z_near: torch.Tensor, z_far: torch.Tensor, samples: int,
                    generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths (R, S) from q(z) ∝ floor + ``occupancy`` (R, DEPTH_BINS) along each ray, and weights 1/(S·q) in µm."""
    width = ((z_far - z_near) / DEPTH_BINS)[:, None]
    mass = DEPTH_FLOOR + occupancy
    mass = mass / mass.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(mass[:, :1]), torch.cumsum(mass, dim=-1)], dim=-1)
    u = (torch.arange(samples, device=z_near.device)
         + torch.rand((len(z_near), samples), generator=generator).to(z_near.device)) / samples
    bins = (torch.searchsorted(cdf, u.contiguous(), right=True) - 1).clamp(0, DEPTH_BINS - 1)
    chosen = torch.gather(mass, 1, bins)
    within = (u - torch.gather(cdf, 1, bins)) / chosen
    z = z_near[:, None] + (bins + within.clamp(0, 1)) * width
    return z, width / (samples * chosen)


@dataclass
class PixelProposal:
    """The depth proposal of every pixel's ray, looked up once: its DEPTH_BINS occupancy bits in one int64.

    A pixel's ray never changes during training, so the occupancy along it is
    read from the grid once (:meth:`of_rays`) and each iteration only unpacks
    the bits of the rays it draws: 8 bytes per pixel (24 MB for the 3 M px of
    19 full-resolution EIs).
    """

    bits: torch.Tensor  # (P,) int64, bit k = occupancy of depth bin k

    @classmethod
    def of_rays(cls, proposal: DepthProposal, x0: torch.Tensor, y0: torch.Tensor, a_x: torch.Tensor,
                a_y: torch.Tensor, z_near: torch.Tensor, z_far: torch.Tensor, chunk: int = 1 << 16) -> "PixelProposal":
        """The bits of P rays (all (P,) tensors), looked up ``chunk`` rays at a time."""
        shifts = torch.arange(DEPTH_BINS, device=x0.device, dtype=torch.int64)
        parts = []
        for start in range(0, len(x0), chunk):
            part = slice(start, start + chunk)
            occupied = proposal.ray_occupancy(x0[part], y0[part], a_x[part], a_y[part], z_near[part], z_far[part])
            parts.append(((occupied > 0).to(torch.int64) << shifts).sum(dim=-1))  # distinct powers of 2: an OR
        bits = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.int64, device=x0.device)
        return cls(bits)

    def occupancy(self, pixels: torch.Tensor) -> torch.Tensor:
        """Occupancy (R, DEPTH_BINS), 0 or 1, of the rays of ``pixels`` (R,)."""
        shifts = torch.arange(DEPTH_BINS, device=pixels.device, dtype=torch.int64)
        return ((self.bits[pixels, None] >> shifts) & 1).to(torch.float32)

    def sample(self, pixels: torch.Tensor, z_near: torch.Tensor, z_far: torch.Tensor, samples: int,
               generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Depths (R, S) and weights of the rays of ``pixels``, as :meth:`DepthProposal.sample` draws them."""
        return proposal_depths(self.occupancy(pixels), z_near, z_far, samples, generator)
