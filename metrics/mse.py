"""Mean squared error of the normalised volumes."""

from __future__ import annotations

import numpy as np

from bench.normalise import NormalisedMetric


class MSE(NormalisedMetric):
    """Mean squared voxel error after normalisation (dimensionless)."""

    name = "mse"
    description = "mean squared error of the normalised volumes"

    def compare(self, v: np.ndarray, t: np.ndarray, problem, instant: int) -> dict[str, float]:
        return {"mse": float(np.mean(np.square(v.astype(np.float64) - t)))}
