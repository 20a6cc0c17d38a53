"""Beamlet velocity by slice-wise normalised cross-correlation (thesis §4.5) on 64³ ground-truth volumes."""

from __future__ import annotations

from bench.velocity import beamlet_displacements

from benchmarks import poiseuille_problem


class BeamletDisplacements:
    """Six beamlets, 64 slices each, between t = 0 and 0.1 s of the Poiseuille ground truth."""

    def setup(self) -> None:
        self.problem = poiseuille_problem(binning=8, grid=64)

    def time_beamlet_displacements(self) -> None:
        p = self.problem
        beamlet_displacements(p.ground_truth[0], p.ground_truth[1], p.eval_grid, p.beamlets, p.dt_s)
