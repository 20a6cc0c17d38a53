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
from bench.neural.sampling import DepthProposal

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
    proposal: DepthProposal | None = None,
) -> torch.Tensor:
    """Rendered intensities (R,) of R rays x(z) = x0 − a_x·z, y(z) = y0 − a_y·z over [z_near, z_far].

    ``field(points_um (N, 3), t (N,))`` returns E (N,) per µm of depth; ``t``
    (R,) is each ray's normalised time. With a ``generator`` the depths are
    jittered within their strata (training), else stratum midpoints. With a
    ``proposal`` as well, the depths follow it and each sample is weighted by
    its inverse density (:class:`bench.neural.sampling.DepthProposal`).
    """
    if proposal is not None and generator is not None:
        z, weights = proposal.sample(x0_um, y0_um, a_x, a_y, z_near_um, z_far_um, samples, generator)
    else:
        z, dz = stratified_depths(z_near_um, z_far_um, samples, generator)
        weights = dz[:, None]
    points = sample_points(x0_um, y0_um, a_x, a_y, z)
    times = t[:, None].expand_as(z)
    values = field(points.reshape(-1, 3), times.reshape(-1)).reshape(z.shape)
    return (values * weights).sum(dim=-1)
