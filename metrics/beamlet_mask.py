"""Quality where the beamlets are: SSIM and NRMSE inside the beamlet mask, and the ghost fraction.

The mask is the truth above 10 % of its maximum, dilated by half a FWHM
(:meth:`bench.core.truth.Truth.beamlet_mask`); the beamlets fill about 2 % of the
volume, so whole-volume figures mostly score the empty background, where a
one-view z-smear is already right. The ghost fraction is the share of the
intensity above the volume's own background that stands out of it outside
the mask (:func:`bench.scoring.quality.ghost_fraction`): smearing along z and
streaks between beamlets raise it, a uniform floor and zero-mean noise do not
(the ``background`` metric reports those), a perfect reconstruction leaves
only the truth's own tails (about 0.4 % for Gaussian beamlets).
"""

from __future__ import annotations

import math

import numpy as np

from bench.core.columns import Column
from bench.scoring.normalise import NormalisedMetric
from bench.scoring.quality import ghost_fraction, mean_ssim, nrmse


class BeamletMask(NormalisedMetric):
    """SSIM (mean of the SSIM map) and NRMSE over the beamlet mask; ghost fraction of the raw volume above its background."""

    name = "beamlet_mask"
    description = "SSIM and NRMSE inside the beamlet mask (truth > 10 % max, dilated FWHM/2); ghost fraction outside, above the background"
    outputs = (
        Column("mask_ssim", "SSIM in beamlets", "", "higher", headline=True, nan_ok=True, short="mask SSIM"),
        Column("mask_nrmse", "NRMSE in beamlets", "", "lower", headline=True, nan_ok=True, short="mask NRMSE"),
        Column("ghost_fraction", "ghost fraction", "", "lower", headline=True, nan_ok=True, digits=".3f",
               short="ghosts"),
    )

    def compute(self, volume: np.ndarray, scoring, instant: int) -> dict[str, float]:
        mask = scoring.mask(instant)
        v, t = scoring.normalised(instant, self.params.normalisation)
        return {
            "mask_ssim": mean_ssim(scoring.ssim_map(instant, self.params.normalisation), mask),
            "mask_nrmse": nrmse(v, t, mask=mask) if mask.any() else math.nan,
            "ghost_fraction": ghost_fraction(volume, mask, scoring.background(instant)),
        }
