"""Mean squared error of the normalised volumes."""

from __future__ import annotations

import numpy as np

from bench.core.columns import Column
from bench.scoring.normalise import NormalisedMetric
from bench.scoring.quality import mse


class MSE(NormalisedMetric):
    """Mean squared voxel error after normalisation (dimensionless)."""

    name = "mse"
    description = "mean squared error of the normalised volumes"
    outputs = (Column("mse", "MSE (volume)", "", "lower"),)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        return {"mse": mse(v, t)}
