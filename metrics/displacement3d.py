"""Three-component displacement of point-like features (crossings, beamlet ends) by 3-D correlation.

The slice-wise velocity (metrics/velocity.py) sees u and v only; where the
tagged pattern has point-like features, a 3-D normalised cross-correlation
of a cube around each one (bench/scoring/features.py) recovers w as well, the
component the FIMic's narrow angular range resolves worst. Scored on the
reconstruction and on the truth itself (the floor of the estimator), over
every pair of consecutive instants; NaN where the layout has no such feature.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.scoring.evaluation import over_pairs_with_floor
from bench.scoring.features import FeatureSettings, feature_displacements, feature_errors
from bench.core.plugins import Metric


def _columns(prefix: str, label: str, headline: bool) -> tuple[Column, ...]:
    return (
        Column(f"{prefix}displacement3d_rms_um", f"3-component feature displacement error{label}", "µm", "lower",
               "pair", headline=headline, nan_ok=True, digits=".3g", short="disp. 3D" if headline else ""),
        Column(f"{prefix}displacement3d_w_rms_um", f"depth (w) displacement error{label}", "µm", "lower", "pair",
               nan_ok=True, digits=".3g"),
        Column(f"{prefix}displacement3d_rejected_frac", f"rejected features{label}", "", "lower", "pair",
               nan_ok=True, digits=".3f"),
    )


class Displacement3D(Metric):
    name = "displacement3d"
    description = "3-component displacement of crossings and beamlet ends by 3-D NCC against the flow map (µm)"
    Params = FeatureSettings
    scope = "pair"
    needs_ground_truth = False
    outputs = _columns("", "", True) + _columns("truth_", " of the truth", False)

    def compute_pair(self, volumes: np.ndarray, scoring) -> tuple[dict[str, float], pd.DataFrame]:
        problem, truth = scoring.problem, scoring.truth
        features = truth.point_features_um(problem.eval_grid)
        nan = {c.name: float("nan") for c in self.outputs}
        if problem.n_instants < 2 or truth.flow_map is None or not len(features):
            return nan, pd.DataFrame()

        def pair_table(stack: np.ndarray, i: int) -> pd.DataFrame:
            at_i = truth.flow_map(features, 0, i) if i else features
            return feature_displacements(stack[i], stack[i + 1], problem.eval_grid, at_i, truth.fwhm_um,
                                         self.params, lambda p: truth.displacement_um(p, i, i + 1))

        values, table = over_pairs_with_floor(volumes, scoring, pair_table, feature_errors)
        return {**nan, **values}, table
