"""Structural similarity (SSIM) of the reconstructed and true volumes, in 3D (thesis §3.3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import ParameterError
from bench.normalise import NormalisationParams, NormalisedMetric
from bench.quality import SSIM_SIGMA, volume_ssim


@dataclass(frozen=True)
class SSIMParams(NormalisationParams):
    sigma: float = SSIM_SIGMA
    """Standard deviation of the Gaussian window, voxels (Wang et al. 2004)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.sigma > 0:
            raise ParameterError(f"ssim.sigma must be a positive number of voxels, not {self.sigma}")


class SSIM(NormalisedMetric):
    """Mean SSIM over Gaussian-weighted 3D windows, data range 1.

    References
    ----------
    Z. Wang, A. C. Bovik, H. R. Sheikh, E. P. Simoncelli, "Image quality
    assessment: from error visibility to structural similarity", IEEE Trans.
    Image Process. 13 (2004) 600–612.
    """

    name = "ssim"
    description = "structural similarity, 3D Gaussian window σ = 1.5 voxels (Wang et al. 2004)"
    Params = SSIMParams

    def compare(self, v: np.ndarray, t: np.ndarray, problem, instant: int) -> dict[str, float]:
        return {"ssim": volume_ssim(v, t, sigma=self.params.sigma)}
