"""The velocity a reconstruction shows when there is no ground truth (real recordings).

Without truth the beamlets' positions are unknown, so each reconstruction
finds its own (:func:`bench.core.beamlet_detection.detect_beamlets`). The
slice-wise correlation of :mod:`bench.core.correlation` measures the
displacement from instant i to i + 1 along those axes, in slices where the
reconstruction itself holds the beamlet. The tables of several methods are
compared with each other by :mod:`bench.scoring.agreement`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.core.beamlet_detection import detect_beamlets
from bench.core.correlation import CorrelationSettings, beamlet_displacements
from bench.core.problem import Problem


def recovered_velocity(volumes: np.ndarray, problem: Problem,
                       settings: CorrelationSettings = CorrelationSettings()) -> pd.DataFrame:
    """Per consecutive pair, beamlet (found at instant i) and slice: displacement (µm), u, v (µm/s), valid.

    Empty when there are fewer than two instants or no beamlet is found."""
    tables = []
    for i in range(problem.n_instants - 1):
        beamlets = detect_beamlets(volumes[i], problem.eval_grid)
        if not beamlets:
            continue
        table = beamlet_displacements(volumes[i], volumes[i + 1], problem.eval_grid, beamlets,
                                      float(problem.times_s[i + 1] - problem.times_s[i]), settings,
                                      truth_t0=volumes[i])
        tables.append(table[table["has_beamlet"]].assign(pair=i, fwhm_um=table["beamlet"].map(
            {b: beamlet.fwhm_um for b, beamlet in enumerate(beamlets)})))
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
