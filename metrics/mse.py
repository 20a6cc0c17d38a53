"""Mean squared error of the normalised volumes."""

from __future__ import annotations

import numpy as np

from bench.columns import Column
from bench.normalise import NormalisedMetric
from bench.quality import mse


class MSE(NormalisedMetric):
    """Mean squared voxel error after normalisation (dimensionless)."""

    name = "mse"
    description = "mean squared error of the normalised volumes"
    outputs = (Column("mse", "MSE (volume)", "", "lower"),)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        return {"mse": mse(v, t)}
