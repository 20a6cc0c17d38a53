"""Beamlet velocity by slice-wise normalised cross-correlation (thesis §4.5) on 64³ ground-truth volumes."""

from __future__ import annotations

from bench.core.correlation import beamlet_displacements

from benchmarks import poiseuille_case


class BeamletDisplacements:
    """Six beamlets, 64 slices each (coarse and fine pass), between t = 0 and 0.1 s of the Poiseuille ground truth."""

    def setup(self) -> None:
        self.problem, self.truth = poiseuille_case(binning=8, grid=64)

    def time_beamlet_displacements(self) -> None:
        p, t = self.problem, self.truth
        beamlet_displacements(t.volumes[0], t.volumes[1], p.eval_grid, t.beamlets, p.dt_s, truth_t0=t.volumes[0])
