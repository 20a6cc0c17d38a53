"""asv benchmarks of FIMic-Bench (how to run them: docs/benchmarking.md).

This package also builds the small inputs the benchmark modules share: a
two-instant Poiseuille problem rendered in memory (one Monte Carlo batch per
instant, binned elemental images, a coarse eval grid), so that every
benchmark's setup takes seconds, not the minutes of a real dataset build.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from bench.simulation.flows import advect
from bench.core.geometry import FIMicGeometry
from bench.core.problem import Problem
from bench.core.registry import default_registry
from bench.simulation.synthesis import ground_truth, render_instant
from bench.core.truth import Truth

POINTS_PER_BEAMLET = 10_000  # one Monte Carlo batch per instant


def poiseuille_problem(binning: int = 8, grid: int = 32) -> Problem:
    """The problem of :func:`poiseuille_case` (what a method sees)."""
    return poiseuille_case(binning, grid)[0]


@lru_cache(maxsize=None)
def poiseuille_case(binning: int = 8, grid: int = 32) -> tuple[Problem, Truth]:
    """The ``poiseuille`` dataset (t = 0 and 0.1 s) rendered in memory: EIs binned ``binning``×, truth on ``grid``³.

    The same rendering and ground truth as :func:`bench.store.datasets.write_synthetic`,
    with a single batch of points per beamlet and without the 16-bit files.
    """
    dataset = default_registry().get("datasets", "poiseuille")
    params = dataset.make_params("quick", {"grid": grid, "batch_points": POINTS_PER_BEAMLET,
                                           "max_points": POINTS_PER_BEAMLET})
    case = dataset().case(params)
    geometry = FIMicGeometry.default()
    beamlets = params.beamlet_array()
    eval_grid = params.eval_grid()
    images, truth = [], []
    for t in case.times_s:
        rendering = render_instant(beamlets, geometry, params=params, transport=case.transport(t))
        images.append(FIMicGeometry.bin_image(rendering.views.astype(np.float32), binning))
        truth.append(ground_truth(beamlets, eval_grid, flow=case.flow, t_s=t, max_step_s=case.max_step_s))
    problem = Problem(
        dataset="poiseuille",
        geometry=geometry.binned(binning),
        images=np.stack(images).astype(np.float32),
        times_s=np.asarray(case.times_s, dtype=np.float64),
        eval_grid=eval_grid,
    )
    times = [float(t) for t in case.times_s]

    def flow_map(points_um: np.ndarray, i: int, j: int) -> np.ndarray:
        """Positions at instant j (µm) of the points at instant i."""
        return advect(case.flow, points_um, times[i], times[j], max_step_s=case.max_step_s)

    return problem, Truth(np.stack(truth).astype(np.float32), beamlets.beamlets, flow_map, beamlets.z_range_um)
