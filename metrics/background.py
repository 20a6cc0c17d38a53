"""The background a method leaves where there is no beamlet: its level and its grain (thesis ch. 5).

Chapter 5 of the thesis says FluidNeRF leaves a lower, smoother background
than RLD on noisy recordings. Both figures are taken outside the beamlet
mask (:meth:`bench.core.truth.Truth.beamlet_mask`), robustly
(:func:`bench.scoring.quality.background`, shared with the ghost fraction
through ``Scoring.background``: the median and 1.4826 · MAD, so
that ghosts and streaks, which the ghost fraction counts, move neither), and
divided by the method's own signal: its mean over the truth's beamlet cores
(truth ≥ half its maximum). So they are free of the volume's scale: 0 for
the truth, 1 and 0 for a uniform volume (the ``constant`` baseline).
"""

from __future__ import annotations

import math

import numpy as np

from bench.core.columns import Column
from bench.core.plugins import Metric

CORE_LEVEL = 0.5  # the beamlet cores: truth ≥ this fraction of its maximum


class Background(Metric):
    """Background level and grain outside the beamlet mask, relative to the signal in the beamlet cores."""

    name = "background"
    description = "background level (median) and grain (1.4826·MAD) outside the beamlet mask over the core signal"
    outputs = (
        Column("background_level", "background level / signal", "", "lower", nan_ok=True, digits=".3f",
               short="bg level"),
        Column("background_rms", "background grain (robust RMS) / signal", "", "lower", nan_ok=True, digits=".3f",
               short="bg RMS"),
    )

    def compute(self, volume: np.ndarray, scoring, instant: int) -> dict[str, float]:
        truth = scoring.truth.volumes[instant]
        core = truth >= CORE_LEVEL * float(truth.max())
        signal = float(volume[core].mean(dtype=np.float64)) if core.any() else math.nan
        level, sigma = scoring.background(instant)
        if not signal > 0:
            return {"background_level": math.nan, "background_rms": math.nan}
        return {"background_level": level / signal, "background_rms": sigma / signal}
