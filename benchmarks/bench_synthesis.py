"""Dataset synthesis: Monte Carlo images of one instant and the analytic ground truth (thesis §3.2)."""

from __future__ import annotations

from bench.core.geometry import FIMicGeometry
from bench.core.registry import default_registry
from bench.simulation.synthesis import ground_truth, render_instant


class PoiseuilleSynthesis:
    """One batch of 10 000 points per beamlet into 19 views; the t = 0.1 s truth on a 32³ and a 64³ grid."""

    params = [32, 64]
    param_names = ["grid"]

    def setup(self, grid: int) -> None:
        dataset = default_registry().get("datasets", "poiseuille")
        self.synthesis = dataset.make_params("quick", {"grid": grid, "batch_points": 10_000, "max_points": 10_000})
        self.case = dataset().case(self.synthesis)
        self.beamlets = self.synthesis.beamlet_array()
        self.geometry = FIMicGeometry.default()

    def time_render_instant(self, grid: int) -> None:
        render_instant(self.beamlets, self.geometry, params=self.synthesis, transport=self.case.transport(0.1))

    def time_ground_truth(self, grid: int) -> None:
        ground_truth(self.beamlets, self.synthesis.eval_grid(), flow=self.case.flow, t_s=0.1,
                     max_step_s=self.case.max_step_s)
