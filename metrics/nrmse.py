"""Normalised root-mean-square error: RMSE / range of the truth (thesis §3.3)."""

from __future__ import annotations

import math

import numpy as np

from bench.normalise import NormalisedMetric


class NRMSE(NormalisedMetric):
    """RMSE divided by max − min of the (normalised) truth; NaN for a constant truth."""

    name = "nrmse"
    description = "root-mean-square error divided by the ground truth's intensity range"

    def compare(self, v: np.ndarray, t: np.ndarray, problem, instant: int) -> dict[str, float]:
        rmse = math.sqrt(float(np.mean(np.square(v.astype(np.float64) - t))))
        span = float(t.max() - t.min())
        return {"nrmse": rmse / span if span > 0 else math.nan}
