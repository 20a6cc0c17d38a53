"""Velocity error: slice-wise cross-correlation of the t₀ and t₁ volumes (thesis §4.5).

Computed on the reconstruction and on the ground-truth volumes themselves:
the latter is the floor that correlation alone allows on this eval grid.
Between every pair of consecutive instants; errors are % of the maximum true
streamwise velocity, counted on the slices where the truth has a beamlet.
"""

from __future__ import annotations


import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.scoring.evaluation import over_pairs_with_floor
from bench.core.plugins import Metric
from bench.scoring.velocity import CorrelationSettings, beamlet_displacements, velocity_errors


def _columns(prefix: str, label: str, headline: bool) -> tuple[Column, ...]:
    return (
        Column(f"{prefix}velocity_rms_pct", f"velocity RMS error{label}", "% u_max", "lower", "pair",
               headline=headline, nan_ok=True, digits=".3g", short="vel. RMS" if headline else ""),
        Column(f"{prefix}velocity_bias_pct", f"velocity bias{label}", "% u_max", "none", "pair", nan_ok=True,
               digits=".3g"),
        Column(f"{prefix}velocity_v_rms_pct", f"cross-stream velocity RMS error{label}", "% u_max", "lower", "pair",
               nan_ok=True, digits=".3g"),
        Column(f"{prefix}velocity_rejected_frac", f"rejected slices{label}", "", "lower", "pair",
               headline=headline, digits=".3f", short="rejected" if headline else ""),
        Column(f"{prefix}velocity_scored_slices", f"slices with a beamlet{label}", "", "none", "pair", digits=".0f"),
    )


class Velocity(Metric):
    name = "velocity"
    description = "beamlet velocity by slice-wise NCC vs the advected centre line: RMS error, bias, rejected"
    Params = CorrelationSettings
    scope = "pair"
    needs_ground_truth = False
    outputs = _columns("", "", True) + _columns("truth_", " of the truth", False)

    def compute_pair(self, volumes: np.ndarray, scoring) -> tuple[dict[str, float], pd.DataFrame]:
        """Errors over every pair of consecutive instants together; the table has a ``pair`` column (i of i → i+1)."""
        problem, truth = scoring.problem, scoring.truth
        if problem.n_instants < 2 or not truth.beamlets or truth.flow_map is None:
            return {}, pd.DataFrame()
        return over_pairs_with_floor(volumes, scoring, lambda stack, i: self._pair(stack, i, problem, truth),
                                     velocity_errors)

    def _pair(self, stack: np.ndarray, i: int, problem, truth) -> pd.DataFrame:
        """Slice-wise displacements from instant i to i + 1, windows at the beamlets' t₀ positions."""
        times = problem.times_s

        def true_step(points_um: np.ndarray) -> np.ndarray:
            """Displacement i → i+1 of the beamlet centre at each depth (its t₀ position moved to instant i in x, y)."""
            at_i = points_um + truth.displacement_um(points_um, 0, i) * np.array([1.0, 1.0, 0.0]) if i else points_um
            return truth.displacement_um(at_i, i, i + 1)

        return beamlet_displacements(stack[i], stack[i + 1], problem.eval_grid, truth.beamlets,
                                     float(times[i + 1] - times[i]), self.params, true_step,
                                     truth_t0=None if truth.volumes is None else truth.volumes[i],
                                     truth_t1=None if truth.volumes is None else truth.volumes[i + 1])
