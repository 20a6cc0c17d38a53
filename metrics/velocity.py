"""Velocity error: slice-wise cross-correlation of the t₀ and t₁ volumes (thesis §4.5).

Computed on the reconstruction and on the ground-truth volumes themselves:
the latter is the floor that correlation alone allows on this eval grid.
Errors are % of the maximum true streamwise velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from bench.errors import ParameterError
from bench.plugins import Metric
from bench.problem import Problem
from bench.velocity import CorrelationSettings, beamlet_displacements, velocity_errors


@dataclass(frozen=True)
class VelocityParams:
    window_um: float = 384.0  # 64 voxels of the 256³ eval grid (thesis §4.5)
    search_margin_um: float = 240.0
    min_peak_ratio: float = 1.2
    min_peak: float = 0.3

    def __post_init__(self) -> None:
        if self.min_peak_ratio < 1 or not 0 <= self.min_peak <= 1:
            raise ParameterError("velocity.min_peak_ratio must be ≥ 1 and velocity.min_peak in [0, 1]")
        CorrelationSettings(self.window_um, self.search_margin_um, self.min_peak_ratio, self.min_peak)


class Velocity(Metric):
    name = "velocity"
    description = "beamlet velocity by slice-wise NCC vs the advected centre line: RMS error, bias, rejected"
    Params = VelocityParams
    scope = "pair"
    needs_ground_truth = False

    def compute_pair(self, volumes: np.ndarray, problem: Problem) -> tuple[dict[str, float], pd.DataFrame]:
        if problem.n_instants < 2 or not problem.beamlets or problem.true_displacement_um is None:
            return {}, pd.DataFrame()
        p = self.params
        settings = CorrelationSettings(p.window_um, p.search_margin_um, p.min_peak_ratio, p.min_peak)
        values: dict[str, float] = {}
        tables = []
        sources = [("recon", volumes), ("truth", problem.ground_truth)]
        for source, stack in sources:
            if stack is None:
                continue
            table = beamlet_displacements(stack[0], stack[1], problem.eval_grid, problem.beamlets, problem.dt_s,
                                          settings, problem.true_displacement_um)
            prefix = "" if source == "recon" else "truth_"
            values.update({prefix + k: v for k, v in velocity_errors(table).items()})
            tables.append(table.assign(source=source))
        return values, pd.concat(tables, ignore_index=True)
