"""Rendering of elemental-image pixels from a scalar field: the line integral.

The tagged dye is optically thin, so a pixel records the emission summed
along its ray, without absorption or alpha compositing (thesis Eq. 3.2):
Î = ∫ E(r(z), t) dz ≈ Σ_k E(r(z_k), t)·Δz_k, the piecewise-constant
quadrature over the S strata of the ray's path through the box. The ray
parameter is the depth z (see :mod:`bench.neural.rays`).
"""

from __future__ import annotations

from typing import Callable

import torch

from bench.neural.rays import sample_points, stratified_depths

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def render(
    field: Field,
    x0_um: torch.Tensor,
    y0_um: torch.Tensor,
    a_x: torch.Tensor,
    a_y: torch.Tensor,
    z_near_um: torch.Tensor,
    z_far_um: torch.Tensor,
    t: torch.Tensor,
    samples: int,
    generator: torch.Generator | None = None,
    depths: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Rendered intensities (R,) of R rays x(z) = x0 − a_x·z, y(z) = y0 − a_y·z over [z_near, z_far].

    ``field(points_um (N, 3), t (N,))`` returns E (N,) per µm of depth; ``t``
    (R,) is each ray's normalised time. With a ``generator`` the depths are
    jittered within their strata (training), else stratum midpoints. Given
    ``depths`` (z (R, S) µm, weights (R, S) µm), e.g. drawn from a depth
    proposal (:class:`bench.neural.sampling.PixelProposal`), they replace both.
    """
    if depths is not None:
        z, weights = depths
    else:
        z, dz = stratified_depths(z_near_um, z_far_um, samples, generator)
        weights = dz[:, None]
    points = sample_points(x0_um, y0_um, a_x, a_y, z)
    times = t[:, None].expand_as(z)
    values = field(points.reshape(-1, 3), times.reshape(-1)).reshape(z.shape)
    return (values * weights).sum(dim=-1)
