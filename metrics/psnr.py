"""Peak signal-to-noise ratio of the normalised volumes: 10·log₁₀(1 / MSE), dB (thesis §3.3)."""

from __future__ import annotations

import math

import numpy as np

from bench.core.columns import Column
from bench.scoring.normalise import NormalisedMetric
from bench.scoring.quality import mse


class PSNR(NormalisedMetric):
    """PSNR with peak 1 (the normalised data range); +inf for identical volumes."""

    name = "psnr"
    description = "peak signal-to-noise ratio 10·log10(1/MSE) of the normalised volumes, dB"
    outputs = (Column("psnr_db", "PSNR", "dB", "higher", digits=".2f"),)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        error = mse(v, t)
        return {"psnr_db": 10.0 * math.log10(1.0 / error) if error > 0 else math.inf}
