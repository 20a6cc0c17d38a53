"""Trivial reconstructions, the floor every real method must beat (docs/architecture.md §1, evaluation principles).

A normalised unweighted back-projection spreads each pixel's value evenly
along its ray, x = Σₙ Aₙᵀbₙ / Σₙ Aₙᵀ1 over the selected views, then resamples
it to the eval grid. With one view (view 10, the optical axis) it is a
z-smear: the right answer for beamlets parallel to the axis at t₀, which is
why whole-volume SSIM cannot rank methods. A constant volume carrying the
measured mean is the other floor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from bench.recon.classical import isotropic_nz, resample, uniform_level
from bench.core.errors import ParameterError
from bench.core.geometry import parse_views
from bench.core.plugins import Method, MonitorCallback
from bench.core.problem import Problem, Reconstruction
from bench.recon.projector import ShiftAddProjector


@dataclass(frozen=True)
class BackProjectionParams:
    views: str = "all"
    """Views to back-project, Table 4.2 notation ("all", "10", "9,10,11", "1-6,9"); must be in the problem."""

    def __post_init__(self) -> None:
        try:
            parse_views(self.views)
        except Exception as exc:
            raise ParameterError(f"views {self.views!r}: {exc}") from None

    def indices(self, problem: Problem, method: str) -> list[int]:
        """Positions in ``problem.images`` of the selected views (a ParameterError naming ``method`` if absent)."""
        numbers = problem.geometry.view_numbers
        chosen = parse_views(self.views)
        if chosen is None:
            return list(range(len(numbers)))
        missing = [n for n in chosen if n not in numbers]
        if missing:
            raise ParameterError(f"{method}.views: views {missing} are not in this problem (it has "
                                 f"{list(numbers)}); choose views from those, e.g. --set "
                                 f"{method}.views={problem.geometry.central_view}")
        return [numbers.index(n) for n in chosen]


def _result(problem: Problem, volumes: np.ndarray, tic: float, monitor: MonitorCallback | None,
            progress: Callable[[int, int], None] | None) -> Reconstruction:
    wall_s = time.perf_counter() - tic
    if progress is not None:
        progress(1, 1)
    if monitor is not None:
        monitor(1, volumes)
    history = pd.DataFrame({"instant": np.arange(problem.n_instants), "iteration": 1, "wall_s": wall_s})
    return Reconstruction(volumes=volumes, history=history, iterations=1, device="cpu")


def back_projection(problem: Problem, indices: list[int]) -> np.ndarray:
    """Σₙ Aₙᵀbₙ / Σₙ Aₙᵀ1 over the views ``indices``, every instant, on the eval grid (float32)."""
    bounds = problem.eval_grid.bounds_um
    projector = ShiftAddProjector(problem.geometry, isotropic_nz(problem.geometry, bounds), bounds_um=bounds)
    weight = np.zeros(projector.shape, dtype=np.float32)
    for n in indices:
        weight += projector.adjoint_view(np.ones(projector.image_shape[1:], dtype=np.float32), n)
    seen = weight > 0
    volumes = np.empty((problem.n_instants, *problem.eval_grid.shape), dtype=np.float32)
    for instant in range(problem.n_instants):
        total = np.zeros(projector.shape, dtype=np.float32)
        for n in indices:
            total += projector.adjoint_view(np.ascontiguousarray(problem.images[instant, n], dtype=np.float32), n)
        volume = np.divide(total, weight, out=np.zeros_like(total), where=seen)
        volumes[instant] = resample(volume, projector.grid, problem.eval_grid)
    return volumes


class BackProjectionBase(Method):
    """Normalised unweighted back-projection of the selected views (module docstring)."""

    baseline = True
    Params = BackProjectionParams

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        tic = time.perf_counter()
        volumes = back_projection(problem, self.params.indices(problem, self.name))
        return _result(problem, volumes, tic, monitor, progress)


class ConstantBase(Method):
    """Every voxel the constant whose projections carry the measured mean intensity."""

    baseline = True

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        tic = time.perf_counter()
        bounds = problem.eval_grid.bounds_um
        projector = ShiftAddProjector(problem.geometry, isotropic_nz(problem.geometry, bounds), bounds_um=bounds)
        volumes = np.empty((problem.n_instants, *problem.eval_grid.shape), dtype=np.float32)
        for instant in range(problem.n_instants):
            images = np.ascontiguousarray(problem.images[instant], dtype=np.float32)
            volumes[instant] = uniform_level(projector, images)
        return _result(problem, volumes, tic, monitor, progress)
