"""The volume quality definitions shared by the metrics and the methods' histories (DESIGN.md §6).

One SSIM (Wang et al. 2004: 3D Gaussian window σ = 1.5 voxels, data range 1)
and one NRMSE (RMSE / truth range) on volumes normalised by
:func:`bench.normalise.normalise_pair`, so a convergence curve in a method's
history reads the same figure as the final metric row.
"""

from __future__ import annotations

import math

import numpy as np
from skimage.metrics import structural_similarity

from bench.normalise import normalise_pair

SSIM_SIGMA = 1.5


def ssim_min_side(sigma: float = SSIM_SIGMA) -> int:
    """Smallest volume side (voxels) that holds one Gaussian window truncated at 3.5 σ."""
    return 2 * int(3.5 * sigma + 0.5) + 1


def volume_ssim(v: np.ndarray, t: np.ndarray, *, sigma: float = SSIM_SIGMA) -> float:
    """SSIM of normalised volumes ``v`` against ``t`` (data range 1); NaN when smaller than a window."""
    if min(t.shape) < ssim_min_side(sigma):
        return math.nan
    return float(structural_similarity(t, v, data_range=1.0, gaussian_weights=True, sigma=sigma,
                                       use_sample_covariance=False))


def history_scores(volume: np.ndarray, truth: np.ndarray, normalisation: str = "percentile") -> dict[str, float]:
    """SSIM and NRMSE of a volume during reconstruction, normalised as the metrics are by default."""
    v, t = normalise_pair(volume, truth, normalisation)
    span = float(t.max() - t.min())
    nrmse = float(np.sqrt(np.mean((v.astype(np.float64) - t) ** 2)) / span) if span > 0 else math.nan
    return {"ssim": volume_ssim(v, t), "nrmse": nrmse}
