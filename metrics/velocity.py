"""Velocity error: slice-wise cross-correlation of the t₀ and t₁ volumes (thesis §4.5).

Computed on the reconstruction and on the ground-truth volumes themselves:
the latter is the floor that correlation alone allows on this eval grid.
Errors are % of the maximum true streamwise velocity, counted on the slices
where the truth has a beamlet.
"""

from __future__ import annotations


import numpy as np
import pandas as pd

from bench.columns import Column
from bench.plugins import Metric
from bench.velocity import CorrelationSettings, beamlet_displacements, velocity_errors


def _columns(prefix: str, label: str, headline: bool) -> tuple[Column, ...]:
    return (
        Column(f"{prefix}velocity_rms_pct", f"velocity RMS error{label}", "% u_max", "lower", "pair",
               headline=headline, nan_ok=True, digits=".3g"),
        Column(f"{prefix}velocity_bias_pct", f"velocity bias{label}", "% u_max", "none", "pair", nan_ok=True,
               digits=".3g"),
        Column(f"{prefix}velocity_v_rms_pct", f"cross-stream velocity RMS error{label}", "% u_max", "lower", "pair",
               nan_ok=True, digits=".3g"),
        Column(f"{prefix}velocity_rejected_frac", f"rejected slices{label}", "", "lower", "pair",
               headline=headline, digits=".3f"),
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
        problem, truth = scoring.problem, scoring.truth
        if problem.n_instants < 2 or not truth.beamlets or truth.displacement_um is None:
            return {}, pd.DataFrame()
        values: dict[str, float] = {}
        tables = []
        for source, stack in (("recon", volumes), ("truth", truth.volumes)):
            if stack is None:
                continue
            table = beamlet_displacements(stack[0], stack[1], problem.eval_grid, truth.beamlets, problem.dt_s,
                                          self.params, truth.displacement_um,
                                          truth_t0=None if truth.volumes is None else truth.volumes[0])
            prefix = "" if source == "recon" else "truth_"
            values.update({prefix + k: v for k, v in velocity_errors(table).items()})
            tables.append(table.assign(source=source))
        return values, pd.concat(tables, ignore_index=True)
