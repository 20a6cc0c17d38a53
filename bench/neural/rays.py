"""Orthographic rays of the FIMic elemental-image pixels and their samples in the box.

The ray of pixel (u, v) of view n is ``r(z) = o + z·d`` with ``o = (x0, y0, 0)``
from :meth:`bench.core.geometry.FIMicGeometry.ray` and ``d = (−a_x, −a_y, 1)``, the
direction straight from the affine calibration (thesis Eq. 3.1), so the ray
parameter is the depth z in µm. With this parameterisation the rendered line
integral ∫E dz is what the orthographic FIMic records: every point of the
volume reaches each view once, whatever the view's tilt (the arc length ds
would weigh oblique views by 1/cos θ, up to 2 % more).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bench.core.geometry import FIMicGeometry, View


def view_direction(view: View) -> np.ndarray:
    """Ray direction per µm of depth, (−a_x, −a_y, 1)."""
    return np.array([-view.a_x, -view.a_y, 1.0])


def pixel_rays(geometry: FIMicGeometry, view: View, u_ei: np.ndarray, v_ei: np.ndarray) -> np.ndarray:
    """Origins (..., 3) in µm, at z = 0, of the rays of EI-local pixels (u_ei column, v_ei row)."""
    ou, ov = geometry.ei_origin(view)
    origin, _ = geometry.ray(view, ou + np.asarray(u_ei, dtype=np.float64), ov + np.asarray(v_ei, dtype=np.float64))
    return origin


def clip_to_box(
    origin_um: np.ndarray, direction: np.ndarray, bounds_um: tuple[tuple[float, float], ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth interval [z_near, z_far] (µm) where the rays ``origin + z·direction`` lie in the box.

    ``direction`` has a z component of 1 (per µm of depth). Returns ``z_near``,
    ``z_far`` and ``hit`` (the ray crosses the box over a positive length);
    rays that miss get z_near = z_far = 0.
    """
    origin = np.asarray(origin_um, dtype=np.float64)
    z_near = np.full(origin.shape[:-1], bounds_um[2][0])
    z_far = np.full(origin.shape[:-1], bounds_um[2][1])
    for axis in (0, 1):
        lo, hi = bounds_um[axis]
        slope = direction[axis]
        o = origin[..., axis]
        if slope == 0:
            inside = (o >= lo) & (o <= hi)
            z_far = np.where(inside, z_far, -np.inf)
            continue
        z_lo, z_hi = (lo - o) / slope, (hi - o) / slope
        z_near = np.maximum(z_near, np.minimum(z_lo, z_hi))
        z_far = np.minimum(z_far, np.maximum(z_lo, z_hi))
    hit = z_far > z_near
    return np.where(hit, z_near, 0.0), np.where(hit, z_far, 0.0), hit


@dataclass
class RayTable:
    """The rays of every pixel of every used view, flattened in (view, v, u) order.

    Attributes are float32 torch tensors of length ``n_views·h·w`` (CPU):
    ``x0_um``, ``y0_um`` (origin at z = 0), ``z_near_um``, ``z_far_um``, and
    per view ``a_x``, ``a_y``; ``hit`` is a bool tensor.
    """

    shape: tuple[int, int, int]
    x0_um: torch.Tensor
    y0_um: torch.Tensor
    z_near_um: torch.Tensor
    z_far_um: torch.Tensor
    hit: torch.Tensor
    a_x: torch.Tensor
    a_y: torch.Tensor

    @classmethod
    def from_geometry(
        cls, geometry: FIMicGeometry, ei_shape: tuple[int, int], bounds_um: tuple[tuple[float, float], ...]
    ) -> "RayTable":
        """Rays of the (h, w) pixels of each view of ``geometry.used_views`` clipped to ``bounds_um``."""
        h, w = ei_shape
        v_ei, u_ei = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x0", "y0", "near", "far", "hit")}
        for view in geometry.used_views:
            origin = pixel_rays(geometry, view, u_ei, v_ei)
            near, far, hit = clip_to_box(origin, view_direction(view), bounds_um)
            for key, value in zip(parts, (origin[..., 0], origin[..., 1], near, far, hit)):
                parts[key].append(value.ravel())

        def f32(key: str) -> torch.Tensor:
            return torch.from_numpy(np.concatenate(parts[key]).astype(np.float32))

        views = geometry.used_views
        return cls(
            shape=(len(views), h, w),
            x0_um=f32("x0"),
            y0_um=f32("y0"),
            z_near_um=f32("near"),
            z_far_um=f32("far"),
            hit=torch.from_numpy(np.concatenate(parts["hit"])),
            a_x=torch.tensor([v.a_x for v in views], dtype=torch.float32),
            a_y=torch.tensor([v.a_y for v in views], dtype=torch.float32),
        )

    @property
    def n_rays(self) -> int:
        return int(self.x0_um.numel())


def stratified_depths(
    z_near: torch.Tensor, z_far: torch.Tensor, n_samples: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample depths (R, S) in [z_near, z_far] and the stratum width Δz (R,).

    The interval is cut into S equal strata; with a ``generator`` one uniform
    depth is drawn per stratum (training: an unbiased estimate of the
    integral), without one the stratum midpoints are used (evaluation).
    """
    r = z_near.shape[0]
    if generator is None:
        u = torch.full((r, n_samples), 0.5, device=z_near.device)
    else:
        u = torch.rand((r, n_samples), generator=generator, device=generator.device).to(z_near.device)
    dz = (z_far - z_near) / n_samples
    steps = torch.arange(n_samples, device=z_near.device, dtype=z_near.dtype)
    return z_near[:, None] + (steps[None] + u) * dz[:, None], dz


def sample_points(
    x0: torch.Tensor, y0: torch.Tensor, a_x: torch.Tensor, a_y: torch.Tensor, z: torch.Tensor
) -> torch.Tensor:
    """Points (R, S, 3) in µm at depths ``z`` (R, S) of rays x(z) = x0 − a_x·z, y(z) = y0 − a_y·z."""
    x = x0[:, None] - a_x[:, None] * z
    y = y0[:, None] - a_y[:, None] * z
    return torch.stack([x, y, z], dim=-1)
