"""Structural similarity (SSIM) of the reconstructed and true volumes, in 3D (thesis §3.3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.core.columns import Column
from bench.core.errors import ParameterError
from bench.scoring.normalise import NormalisationParams, NormalisedMetric
from bench.scoring.quality import SSIM_SIGMA, mean_ssim


@dataclass(frozen=True)
class SSIMParams(NormalisationParams):
    sigma: float = SSIM_SIGMA
    """Standard deviation of the Gaussian window, voxels (Wang et al. 2004)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.sigma > 0:
            raise ParameterError(f"ssim.sigma must be a positive number of voxels, not {self.sigma}")


class SSIM(NormalisedMetric):
    """Mean SSIM over Gaussian-weighted 3D windows of the whole volume, data range 1.

    The thesis' figure; it rewards an empty background, so a z-smear of one
    view scores high at t₀. The headline figure is ``mask_ssim`` (metrics/beamlet_mask.py).

    References
    ----------
    Z. Wang, A. C. Bovik, H. R. Sheikh, E. P. Simoncelli, "Image quality
    assessment: from error visibility to structural similarity", IEEE Trans.
    Image Process. 13 (2004) 600–612.
    """

    name = "ssim"
    description = "structural similarity of the whole volume, 3D Gaussian window σ = 1.5 voxels (Wang et al. 2004)"
    Params = SSIMParams
    outputs = (Column("ssim", "SSIM (volume)", "", "higher", nan_ok=True),)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        p = self.params
        return {"ssim": mean_ssim(scoring.ssim_map(instant, p.normalisation, p.sigma), sigma=p.sigma)}
