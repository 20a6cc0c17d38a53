"""Shared frame of the classical (voxel, iterative) methods: MART, SART and RLD.

A classical method reconstructs every instant independently on the grid of a
:class:`bench.projector.ShiftAddProjector` (lateral pitch = object-space pixel
size), records a tidy history while it iterates, and resamples the result
trilinearly onto the problem's eval grid (DESIGN.md §4). A method only says
how it starts (:meth:`ClassicalMethod.start`) and how one iteration, a sweep
over all views, updates the volume (:meth:`ClassicalMethod.iterate`).

History columns: ``instant``, ``iteration`` (0 = the start volume),
``wall_s`` (solver time since the start of the instant; the monitoring below
is not counted), ``residual`` = ‖b − A·x‖ / ‖b‖ over all views, and, with
ground truth, ``ssim`` / ``nrmse`` of the resampled volume every
``eval_every`` iterations (NaN in between).

The projector sums voxels without a Δz factor, so a reconstructed voxel
holds intensity per slice: the scale of the volume depends on ``nz`` (metrics
normalise it away).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

import numpy as np
import pandas as pd
from scipy.ndimage import affine_transform

from bench.errors import DatasetError, ParameterError
from bench.geometry import FIMicGeometry
from bench.plugins import Method
from bench.problem import DEFAULT_BOUNDS_UM, EvalGrid, Problem, Reconstruction
from bench.projector import ShiftAddProjector
from bench.quality import history_scores



@dataclass(frozen=True)
class ClassicalParams:
    """Parameters shared by MART, SART and RLD (defaults: the paper profile).

    The thesis gives no settings for the classical methods; each method's
    defaults follow its usual literature values.
    """

    iterations: int = 10
    """Sweeps over all views per instant (≥ 1)."""
    relaxation: float = 1.0
    """Step factor (MART μ, SART λ, RLD exponent), dimensionless, in (0, bound)."""
    time_budget_s: float | None = None
    """Stop an instant once its solver time exceeds this, s (None: no budget)."""
    nz: int | None = None
    """Reconstruction slices along z (None: isotropic voxels, z pitch ≈ lateral pitch)."""
    eval_every: int = 1
    """Score the volume against the ground truth (SSIM, NRMSE) every this many iterations."""

    # Upper bound of ``relaxation`` and whether it is allowed itself.
    relaxation_bound: ClassVar[tuple[float, bool]] = (2.0, False)

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ParameterError(f"iterations must be ≥ 1, not {self.iterations}")
        bound, inclusive = self.relaxation_bound
        within = self.relaxation <= bound if inclusive else self.relaxation < bound
        if not (math.isfinite(self.relaxation) and self.relaxation > 0 and within):
            interval = f"(0, {bound:g}{']' if inclusive else ')'}"
            raise ParameterError(f"relaxation must lie in {interval}, not {self.relaxation}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ParameterError(f"time_budget_s must be > 0 s or None, not {self.time_budget_s}")
        if self.nz is not None and self.nz < 1:
            raise ParameterError(f"nz must be ≥ 1 slices or None (isotropic), not {self.nz}")
        if self.eval_every < 1:
            raise ParameterError(f"eval_every must be ≥ 1 iterations, not {self.eval_every}")


def isotropic_nz(geometry: FIMicGeometry, bounds_um=DEFAULT_BOUNDS_UM) -> int:
    """Slices that make the z pitch closest to the lateral pitch ``geometry.um_per_px``."""
    z0, z1 = bounds_um[2]
    return max(1, round((z1 - z0) / geometry.um_per_px))


def resample(volume: np.ndarray, source: EvalGrid, target: EvalGrid) -> np.ndarray:
    """Trilinear resampling of ``volume`` on ``source`` to the voxel centres of ``target``.

    Outside the source grid the volume is 0 (interpolation towards 0 over the
    last half voxel, ``mode='grid-constant'``).
    """
    scale, offset = [], []
    for axis, ds, dt in zip("zyx", source.spacing_um[::-1], target.spacing_um[::-1]):
        scale.append(dt / ds)
        offset.append((target.axis_um(axis)[0] - source.axis_um(axis)[0]) / ds)
    return affine_transform(
        np.asarray(volume, dtype=np.float32), np.array(scale), offset=offset, output_shape=target.shape,
        order=1, mode="grid-constant", cval=0.0, prefilter=False,
    )


def projection_residual(projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray) -> float:
    """‖b − A·x‖ / ‖b‖ over all views (0 when both vanish)."""
    b = images.astype(np.float64)
    # Sums of squares, not np.linalg.norm: BLAS threads fight numba's on few cores.
    diff = math.sqrt(np.square(b - projector.forward(volume)).sum())
    norm = math.sqrt(np.square(b).sum())
    return diff / norm if norm > 0 else diff


def uniform_level(projector: ShiftAddProjector, images: np.ndarray) -> float:
    """Constant voxel value whose projections carry the measured total intensity, Σb / Σ(A·1)."""
    seen = float(projector.ones_forward.sum(dtype=np.float64))
    return float(images.sum(dtype=np.float64)) / seen if seen > 0 else 0.0


class ClassicalMethod(Method):
    """A voxel method iterating on the shift-and-add projector; subclasses define the update."""

    Params: ClassVar[type] = ClassicalParams

    @property
    def psf_sigma_px(self) -> float:
        """Gaussian PSF of the projector's forward model, EI px (0 unless a method models one)."""
        return 0.0

    def projector(self, problem: Problem) -> ShiftAddProjector:
        """The projector of ``problem``: its geometry and measurement box, ``nz`` slices."""
        bounds = problem.eval_grid.bounds_um
        nz = self.params.nz if self.params.nz is not None else isotropic_nz(problem.geometry, bounds)
        return ShiftAddProjector(
            problem.geometry, nz, bounds_um=bounds, psf_sigma_px=self.psf_sigma_px
        )

    def start(self, projector: ShiftAddProjector, images: np.ndarray) -> tuple[np.ndarray, Any]:
        """Start volume (nz, ny, nx) float32 and the state ``iterate`` reuses."""
        raise NotImplementedError

    def iterate(self, projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray, state: Any) -> np.ndarray:
        """One sweep over all views; may update ``volume`` in place; returns it."""
        raise NotImplementedError

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None) -> Reconstruction:
        """Reconstruct every instant of ``problem.images`` independently (see module docstring)."""
        p = self.params
        projector = self.projector(problem)
        if problem.images.shape[1:] != projector.image_shape:
            raise DatasetError(
                f"images are {problem.images.shape[1:]} (views, h, w) but the geometry gives "
                f"{projector.image_shape}: bin the EIs as geometry.binning = {problem.geometry.binning} says"
            )
        volumes = np.empty((problem.n_instants, *problem.eval_grid.shape), dtype=np.float32)
        rows: list[dict[str, float]] = []
        done_per_instant, budget_hit = [], []
        total = problem.n_instants * p.iterations
        for instant in range(problem.n_instants):
            images = np.ascontiguousarray(problem.images[instant], dtype=np.float32)
            truth = problem.ground_truth[instant] if problem.ground_truth is not None else None

            def record(iteration: int, volume: np.ndarray, wall_s: float, last: bool) -> None:
                row = {"instant": instant, "iteration": iteration, "wall_s": wall_s,
                       "residual": projection_residual(projector, volume, images),
                       "ssim": float("nan"), "nrmse": float("nan")}
                if truth is not None and (iteration % p.eval_every == 0 or last):
                    row.update(history_scores(resample(volume, projector.grid, problem.eval_grid), truth))
                rows.append(row)

            tic = time.perf_counter()
            volume, state = self.start(projector, images)
            wall_s = time.perf_counter() - tic
            record(0, volume, wall_s, last=False)
            iteration = 0
            while iteration < p.iterations:
                tic = time.perf_counter()
                volume = self.iterate(projector, volume, images, state)
                wall_s += time.perf_counter() - tic
                iteration += 1
                out_of_time = p.time_budget_s is not None and wall_s >= p.time_budget_s
                last = iteration == p.iterations or out_of_time
                record(iteration, volume, wall_s, last)
                if progress is not None:
                    progress(instant * p.iterations + iteration, total)
                if last:
                    break
            done_per_instant.append(iteration)
            budget_hit.append(iteration < p.iterations)
            if progress is not None and iteration < p.iterations:
                progress((instant + 1) * p.iterations, total)
            volumes[instant] = resample(volume, projector.grid, problem.eval_grid)
        history = pd.DataFrame(rows, columns=["instant", "iteration", "wall_s", "residual", "ssim", "nrmse"])
        return Reconstruction(
            volumes=volumes,
            history=history,
            iterations=min(done_per_instant),
            device="cpu",
            info={
                "recon_shape": list(projector.shape),
                "recon_spacing_um": list(projector.grid.spacing_um),
                "psf_sigma_px": projector.psf_sigma_px,
                "iterations_per_instant": done_per_instant,
                "stopped_by_time_budget": budget_hit,
            },
        )
