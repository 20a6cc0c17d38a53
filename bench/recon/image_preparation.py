"""The image preparation of Tomo-PIV before MART (Scarano 2013, *Meas. Sci. Technol.* 24 012001, §4.1).

A multiplicative method reads a zero pixel as "nothing on this ray" and a
noisy pixel as a ratio to match exactly. At full resolution under ``lab``
imaging, 40 % of the background pixels are clipped noise at 0 and the rest
noise around a floor: MART multiplies that noise into every voxel. Tomo-PIV
therefore smooths each view with a small Gaussian, subtracts its background
level and thresholds it, so that a zero means empty and the beamlets stand
on a clean background.

Held-out pixels (:mod:`bench.recon.holdout`) stay independent of the fit:
the smoothing is a normalised convolution over the fitted pixels only, the
level is measured on them, and a held-out pixel keeps its own (unsmoothed)
value less the same level, which is what its prediction is compared with.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.stats import median_abs_deviation


def tomo_piv_prepared(images: np.ndarray, held_out: np.ndarray | None, sigma_px: float,
                      threshold_sigma: float | None) -> np.ndarray:
    """Each view of ``images`` (views, h, w) smoothed (Gaussian σ ``sigma_px`` binned px; 0: none), less its
    background level (median of the fitted pixels) plus ``threshold_sigma`` robust σ (None: no level taken
    off), clipped at 0; float32. ``held_out`` (views, h, w) bool marks pixels left out of the fit."""
    out = np.empty(images.shape, dtype=np.float32)
    for n, view in enumerate(images.astype(np.float64)):
        fitted = np.ones(view.shape, dtype=bool) if held_out is None else ~held_out[n]
        smooth = view
        if sigma_px > 0:
            weight = gaussian_filter(fitted.astype(np.float64), sigma_px)
            smooth = gaussian_filter(np.where(fitted, view, 0.0), sigma_px) / np.maximum(weight, 1e-12)
        level = 0.0
        if threshold_sigma is not None and fitted.any():
            values = smooth[fitted]
            level = float(np.median(values)) + threshold_sigma * float(median_abs_deviation(values, scale="normal"))
        out[n] = np.maximum(np.where(fitted, smooth, view) - level, 0.0)
    return out
