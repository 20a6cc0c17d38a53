"""The volume quality definitions every metric uses (docs/architecture.md §6), on normalised volumes.

One SSIM (Wang et al. 2004: 3D Gaussian window σ = 1.5 voxels, data range 1),
one MSE and one NRMSE (RMSE / truth range), each optionally restricted to a
mask of voxels (the beamlet mask of :meth:`bench.core.truth.Truth.beamlet_mask`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import median_abs_deviation
from skimage.metrics import structural_similarity

SSIM_SIGMA = 1.5


def ssim_min_side(sigma: float = SSIM_SIGMA) -> int:
    """Smallest volume side (voxels) that holds one Gaussian window truncated at 3.5 σ."""
    return 2 * int(3.5 * sigma + 0.5) + 1


def ssim_map(v: np.ndarray, t: np.ndarray, *, sigma: float = SSIM_SIGMA) -> np.ndarray | None:
    """The local SSIM of normalised volumes ``v`` against ``t`` (data range 1) at every voxel; None when
    the volume is smaller than a window."""
    if min(t.shape) < ssim_min_side(sigma):
        return None
    _, full = structural_similarity(t, v, data_range=1.0, gaussian_weights=True, sigma=sigma,
                                    use_sample_covariance=False, full=True)
    return full


def mean_ssim(full: np.ndarray | None, mask: np.ndarray | None = None, *, sigma: float = SSIM_SIGMA) -> float:
    """SSIM from its map: the mean over the volume less a window radius at each face (as scikit-image
    does) or over ``mask``; NaN without a map or for an empty mask."""
    if full is None or (mask is not None and not mask.any()):
        return math.nan
    if mask is not None:
        return float(full[mask].mean())
    pad = (ssim_min_side(sigma) - 1) // 2
    return float(full[tuple(slice(pad, n - pad) for n in full.shape)].mean(dtype=np.float64))


def volume_ssim(v: np.ndarray, t: np.ndarray, *, sigma: float = SSIM_SIGMA, mask: np.ndarray | None = None) -> float:
    """SSIM of normalised volumes ``v`` against ``t`` (data range 1), the mean of the SSIM map over
    ``mask`` when given; NaN when the volume is smaller than a window or the mask is empty."""
    return mean_ssim(ssim_map(v, t, sigma=sigma), mask, sigma=sigma)


def mse(v: np.ndarray, t: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared error of ``v`` against ``t`` (over ``mask`` when given; NaN for an empty mask)."""
    diff = v.astype(np.float64) - t
    if mask is not None:
        diff = diff[mask]
    return float(np.mean(np.square(diff))) if diff.size else math.nan


def nrmse(v: np.ndarray, t: np.ndarray, mask: np.ndarray | None = None) -> float:
    """RMSE (over ``mask`` when given) divided by the whole truth's range max − min; NaN for a constant truth."""
    span = float(t.max() - t.min())
    return math.sqrt(mse(v, t, mask)) / span if span > 0 else math.nan


GHOST_LEVEL_SIGMA = 3.0  # intensity this many background σ above the background level stands out of the noise


def background(volume: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(level, σ) of ``volume`` outside ``mask``: the median, and the robust spread 1.4826 · MAD.

    Robust on purpose: a few streaks or ghosts outside the mask move neither;
    the level is the floor a method leaves (a noise bias, a smear), σ its
    grain. NaN for an empty background.
    """
    outside = volume[~mask].astype(np.float64)
    if not outside.size:
        return math.nan, math.nan
    return float(np.median(outside)), float(median_abs_deviation(outside, scale="normal"))


def ghost_fraction(volume: np.ndarray, mask: np.ndarray, level_sigma: tuple[float, float] | None = None) -> float:
    """Of the intensity that stands out of the background, the share outside ``mask``.

    With (level, σ) = :func:`background`, each voxel stands out by
    max(v − level − 3σ, 0): what a method puts where there is no beamlet
    beyond its own noise floor and grain (streaks, z-smear, ghost particles)
    against what it puts in the beamlets. A uniform floor or zero-mean noise
    adds almost nothing (3σ leaves 0.04 % of a normal noise's mean excess); the
    truth's own Gaussian tails give about 0.4 %. NaN when nothing stands out. ``level_sigma``: the
    :func:`background` of ``volume`` and ``mask`` where already known.
    """
    level, sigma = level_sigma if level_sigma is not None else background(volume, mask)
    standing_out = np.maximum(volume.astype(np.float64) - level - GHOST_LEVEL_SIGMA * sigma, 0.0)
    total = float(standing_out.sum())
    return float(standing_out[~mask].sum()) / total if total > 0 else math.nan
