"""Velocity error: of a method's own displacement field, and of the slice-wise cross-correlation of its volumes.

The correlation (thesis §4.5) is computed on the reconstruction and on the
ground-truth volumes themselves: the latter is the floor that correlation
alone allows on this eval grid. A method that reports a displacement field
(``Reconstruction.displacement_um``, a joint method) is scored by that field,
sampled at the points and on the slices the correlation scores; its
correlation estimate stays beside it in the ``velocity_corr_*`` columns. For
every other method the ``velocity_corr_*`` columns repeat the main ones, so
that one column compares the correlation of every method. Between every pair
of consecutive instants; errors are % of the maximum true streamwise
velocity, counted on the slices where the truth has a beamlet. The
out-of-plane error ``velocity_w_rms_pct`` needs a field (NaN otherwise:
slice-wise correlation does not measure w).
"""

from __future__ import annotations


import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.core.correlation import CorrelationSettings, beamlet_displacements
from bench.core.plugins import Metric
from bench.scoring.evaluation import over_pairs_with_floor
from bench.scoring.velocity import field_displacements, velocity_errors

CORR = "velocity_corr_"
"""Prefix of the correlation estimate's columns: ``velocity_rms_pct`` → ``velocity_corr_rms_pct``."""


def _columns(head: str, label: str, headline: bool) -> tuple[Column, ...]:
    """The velocity columns named ``<head>rms_pct`` etc. (``head``: ``velocity_``, ``velocity_corr_``,
    ``truth_velocity_``)."""
    return (
        Column(f"{head}rms_pct", f"velocity RMS error{label}", "% u_max", "lower", "pair",
               headline=headline, nan_ok=True, digits=".3g", short="vel. RMS" if headline else ""),
        Column(f"{head}bias_pct", f"velocity bias{label}", "% u_max", "none", "pair", nan_ok=True, digits=".3g"),
        Column(f"{head}v_rms_pct", f"cross-stream velocity RMS error{label}", "% u_max", "lower", "pair",
               nan_ok=True, digits=".3g"),
        Column(f"{head}rejected_frac", f"rejected slices{label}", "", "lower", "pair",
               headline=headline, digits=".3f", short="rejected" if headline else ""),
        Column(f"{head}scored_slices", f"slices with a beamlet{label}", "", "none", "pair", digits=".0f"),
    )


def _corr(name: str) -> str:
    """The correlation estimate's column of a main velocity column."""
    return name.replace("velocity_", CORR, 1)


class Velocity(Metric):
    name = "velocity"
    description = ("beamlet velocity vs the advected centre line: the method's own field where it reports one, "
                   "else slice-wise NCC; RMS error, bias, rejected, w")
    Params = CorrelationSettings
    scope = "pair"
    needs_ground_truth = False
    outputs = (_columns("velocity_", "", True)
               + (Column("velocity_w_rms_pct", "out-of-plane (w) velocity RMS error of the method's field", "% u_max",
                         "lower", "pair", nan_ok=True, digits=".3g"),)
               + _columns(CORR, " of the correlation", False) + _columns("truth_velocity_", " of the truth", False))

    def compute_pair(self, volumes: np.ndarray, scoring) -> tuple[dict[str, float], pd.DataFrame]:
        """Errors over every pair of consecutive instants together; the table has ``pair`` and ``source``
        (``recon``, ``truth``, and ``field`` for a method's field) columns."""
        problem, truth = scoring.problem, scoring.truth
        if problem.n_instants < 2 or not truth.beamlets or truth.flow_map is None:
            return {}, pd.DataFrame()
        values, table = over_pairs_with_floor(volumes, scoring, lambda stack, i: self._pair(stack, i, problem, truth),
                                              velocity_errors)
        correlation = {k: v for k, v in values.items() if not k.startswith("truth_")}
        values.update({_corr(k): v for k, v in correlation.items()})
        field = scoring.displacement_um
        if field is None:
            return {**values, "velocity_w_rms_pct": float("nan")}, table
        recon = table[table["source"] == "recon"]
        fields = pd.concat([field_displacements(recon[recon["pair"] == i], field[i], problem.eval_grid,
                                                float(problem.times_s[i + 1] - problem.times_s[i]),
                                                lambda p, i=i: self._at_instant(p, i, truth),
                                                lambda p, i=i: truth.displacement_um(p, i, i + 1)).assign(pair=i)
                            for i in range(problem.n_instants - 1)], ignore_index=True)
        values.update(velocity_errors(fields))
        return values, pd.concat([table, fields.assign(source="field")], ignore_index=True)

    @staticmethod
    def _at_instant(points_um: np.ndarray, i: int, truth) -> np.ndarray:
        """Beamlet-centre points at t₀ moved to instant i in x, y (the depth of the slice kept)."""
        return points_um + truth.displacement_um(points_um, 0, i) * np.array([1.0, 1.0, 0.0]) if i else points_um

    def _pair(self, stack: np.ndarray, i: int, problem, truth) -> pd.DataFrame:
        """Slice-wise displacements from instant i to i + 1, windows at the beamlets' t₀ positions."""
        return beamlet_displacements(stack[i], stack[i + 1], problem.eval_grid, truth.beamlets,
                                     float(problem.times_s[i + 1] - problem.times_s[i]), self.params,
                                     lambda p: truth.displacement_um(self._at_instant(p, i, truth), i, i + 1),
                                     truth_t0=None if truth.volumes is None else truth.volumes[i],
                                     truth_t1=None if truth.volumes is None else truth.volumes[i + 1])
