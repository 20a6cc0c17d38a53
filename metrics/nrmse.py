"""Normalised root-mean-square error: RMSE / range of the truth (thesis §3.3)."""

from __future__ import annotations

import numpy as np

from bench.core.columns import Column
from bench.scoring.normalise import NormalisedMetric
from bench.scoring.quality import nrmse


class NRMSE(NormalisedMetric):
    """RMSE over the whole volume divided by max − min of the (normalised) truth; NaN for a constant truth."""

    name = "nrmse"
    description = "root-mean-square error of the whole volume divided by the ground truth's intensity range"
    outputs = (Column("nrmse", "NRMSE (volume)", "", "lower", nan_ok=True),)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        return {"nrmse": nrmse(v, t)}
