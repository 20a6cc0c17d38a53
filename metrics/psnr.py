"""Peak signal-to-noise ratio of the normalised volumes: 10·log₁₀(1 / MSE), dB (thesis §3.3)."""

from __future__ import annotations

import math

import numpy as np

from bench.normalise import NormalisedMetric


class PSNR(NormalisedMetric):
    """PSNR with peak 1 (the normalised data range); +inf for identical volumes."""

    name = "psnr"
    description = "peak signal-to-noise ratio 10·log10(1/MSE) of the normalised volumes, dB"

    def compare(self, v: np.ndarray, t: np.ndarray, problem, instant: int) -> dict[str, float]:
        mse = float(np.mean(np.square(v.astype(np.float64) - t)))
        return {"psnr_db": 10.0 * math.log10(1.0 / mse) if mse > 0 else math.inf}
