"""Shared frame of the classical (voxel, iterative) methods: MART, SART and RLD.

A classical method reconstructs every instant independently on the grid of a
:class:`bench.recon.projector.ShiftAddProjector` (lateral pitch = object-space pixel
size), the instants in lockstep (iteration k of every instant before
iteration k + 1), so each iterate is a whole stack the engine can score,
velocity included. The result is resampled trilinearly onto the problem's eval
grid (docs/architecture.md §4). A method only says how it starts
(:meth:`ClassicalMethod.start`) and how one iteration, a sweep over all views,
updates the volume (:meth:`ClassicalMethod.iterate`).

The iteration count is chosen from the images alone (:mod:`bench.recon.holdout`):
a random ``holdout_fraction`` of every view's pixels is left out of the fit
(``keep`` = 0 there, which :meth:`ClassicalMethod.start` hands to the
method), the iterate's prediction of them is scored after every iteration,
and the method stops once ``patience`` iterations brought no lower mean
held-out error over the instants; it returns the iterate with the lowest
(one iteration for all instants, so the returned stack is an iterate, and
the velocity compares instants at the same iteration). ``iterations`` is
the most it runs; ``holdout_fraction = 0`` fits every pixel and runs them all.

History columns (the method's own diagnostics): ``instant``, ``iteration``
(0 = the start volume), ``wall_s`` (solver time of all instants so far),
``residual`` = ‖b − A·x‖ / ‖b‖ over all views, ``heldout_error`` (NaN
without held-out pixels). Every ``eval_every`` iterations, at the last one
and at the returned one, the resampled stack goes to the engine's monitor,
which scores it.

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
from numba import njit, prange
from scipy.ndimage import affine_transform

from bench.core.errors import DatasetError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.plugins import Method, MonitorCallback
from bench.core.problem import DEFAULT_BOUNDS_UM, EvalGrid, Problem, Reconstruction
from bench.recon.holdout import EarlyStopping, heldout_error, holdout_mask
from bench.recon.projector import ShiftAddProjector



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
    """Stop once the solver time of all instants together exceeds this, s (None: no budget)."""
    nz: int | None = None
    """Reconstruction slices along z (None: isotropic voxels, z pitch ≈ lateral pitch)."""
    eval_every: int = 1
    """Hand the volumes to the engine's monitor for scoring every this many iterations."""
    holdout_fraction: float = 0.07
    """Fraction of every view's pixels held out of the fit to choose the iteration (0: fit all pixels and run
    every iteration), module :mod:`bench.recon.holdout`."""
    holdout_seed: int = 0
    """Seed of the held-out pixels."""
    patience: int = 5
    """Iterations without a lower held-out error before the method stops."""
    holdout_tolerance: float = 0.01
    """Relative held-out error within which a later iterate counts as good as the best and is preferred (the
    sharper one): about 1.5× the relative spread 1/√(2N) of the norm of N ≈ 13 000 held-out pixels' errors at
    quick size (docs/decisions.md, "Stopping without the truth")."""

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
        if not (math.isfinite(self.holdout_fraction) and 0 <= self.holdout_fraction < 0.5):
            raise ParameterError(f"holdout_fraction must lie in [0, 0.5), not {self.holdout_fraction}")
        if self.patience < 1:
            raise ParameterError(f"patience must be ≥ 1 iterations, not {self.patience}")
        if not (math.isfinite(self.holdout_tolerance) and 0 <= self.holdout_tolerance < 1):
            raise ParameterError(f"holdout_tolerance must lie in [0, 1), not {self.holdout_tolerance}")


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


def _relative_residual(projection: np.ndarray, images: np.ndarray) -> float:
    """‖b − p‖ / ‖b‖ of a projection p (0 when both vanish)."""
    b = images.astype(np.float64)
    # Sums of squares, not np.linalg.norm: BLAS threads fight numba's on few cores.
    diff = math.sqrt(np.square(b - projection).sum())
    norm = math.sqrt(np.square(b).sum())
    return diff / norm if norm > 0 else diff


def uniform_level(projector: ShiftAddProjector, images: np.ndarray, keep: np.ndarray | None = None) -> float:
    """Constant voxel value whose projections carry the measured total intensity, Σb / Σ(A·1), over the pixels
    where ``keep`` is 1 (None: every pixel)."""
    rays = projector.ones_forward if keep is None else projector.ones_forward * keep
    measured = images if keep is None else images * keep
    seen = float(rays.sum(dtype=np.float64))
    return float(measured.sum(dtype=np.float64)) / seen if seen > 0 else 0.0


@njit(parallel=True, fastmath=False, cache=True)
def multiplicative_update(volume, back, inv_sensitivity, lam):  # pragma: no cover - compiled
    """volume ← volume · (back · inv_sensitivity)^λ, elementwise over flat arrays (RLD's update).

    Compiled here, in an importable engine module, not in a plug-in file: numba's cache records the module a
    kernel was compiled in, and a plug-in file is loaded under a name of the registry's own."""
    for i in prange(volume.size):
        factor = back[i] * inv_sensitivity[i]
        volume[i] *= factor if lam == 1 else factor ** lam


def reciprocal(a: np.ndarray) -> np.ndarray:
    """1/a where a > 0, else 0, as float32: the inverse sensitivities and ray weights of SART and RLD."""
    a = np.asarray(a, dtype=np.float32)
    return np.divide(1, a, out=np.zeros(a.shape, dtype=np.float32), where=a > 0)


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

    def start(self, projector: ShiftAddProjector, images: np.ndarray, keep: np.ndarray | None
              ) -> tuple[np.ndarray, Any]:
        """Start volume (nz, ny, nx) float32 and the state ``iterate`` reuses; the fit uses the pixels where
        ``keep`` (views, h, w) float32 is 1 and ignores those where it is 0 (None: every pixel)."""
        raise NotImplementedError

    def iterate(self, projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray, state: Any) -> np.ndarray:
        """One sweep over all views; may update ``volume`` in place; returns it."""
        raise NotImplementedError

    def fitting_data(self, problem: Problem, projector: ShiftAddProjector
                     ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
        """Each instant's images (views, h, w) float32 and its held-out mask (True: held out; None: none)."""
        if problem.images.shape[1:] != projector.image_shape:
            raise DatasetError(
                f"images are {problem.images.shape[1:]} (views, h, w) but the geometry gives "
                f"{projector.image_shape}: bin the EIs as geometry.binning = {problem.geometry.binning} says"
            )
        p = self.params
        images = [np.ascontiguousarray(b, dtype=np.float32) for b in problem.images]
        masks = [holdout_mask(b, p.holdout_fraction, p.holdout_seed + i) if p.holdout_fraction > 0 else None
                 for i, b in enumerate(images)]
        return images, masks

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        """Reconstruct every instant of ``problem.images`` independently, in lockstep (module docstring)."""
        projector = self.projector(problem)
        images, masks = self.fitting_data(problem, projector)
        solved = self.solve(problem, projector, images, masks, progress=progress, monitor=monitor)
        return Reconstruction(volumes=on_eval_grid(solved.volumes, projector, problem), history=solved.history,
                              iterations=solved.iterations, device="cpu", info=solved.info(projector))

    def solve(self, problem: Problem, projector: ShiftAddProjector, images: list[np.ndarray],
              masks: list[np.ndarray | None], starts: list[np.ndarray] | None = None, first_iteration: int = 0,
              progress: Callable[[int, int], None] | None = None, monitor: MonitorCallback | None = None) -> "Solved":
        """One lockstep run over the instants from :meth:`start`'s volumes, or from ``starts`` (one volume per
        instant on the projector's grid, copied) with :meth:`start`'s state; iterations are numbered from
        ``first_iteration`` (0 = the start volumes) in the history and for the monitor."""
        p = self.params
        stopping = EarlyStopping(p.patience, tolerance=p.holdout_tolerance)
        rows: list[dict[str, float]] = []
        scored: set[int] = set()
        best: list[np.ndarray] = []

        def report(iteration: int, volumes: list[np.ndarray]) -> None:
            if monitor is not None:
                scored.add(iteration)
                monitor(first_iteration + iteration, lambda: on_eval_grid(volumes, projector, problem))

        def record(iteration: int, volumes: list[np.ndarray], wall_s: float) -> None:
            """History rows; the held-out error of the mean over instants picks the best iterate."""
            errors = []
            for instant, (volume, b, mask) in enumerate(zip(volumes, images, masks)):
                projection = projector.forward(volume)
                errors.append(heldout_error(projection, b, mask) if mask is not None else math.nan)
                rows.append({"instant": instant, "iteration": first_iteration + iteration, "wall_s": wall_s,
                             "residual": _relative_residual(projection, b), "heldout_error": errors[-1]})
            if masks[0] is not None and stopping.update(iteration, float(np.mean(errors))):
                if not best:  # one buffer per instant, refilled at every new best (iterates change in place)
                    best[:] = [np.empty_like(v) for v in volumes]
                for kept, volume in zip(best, volumes):
                    np.copyto(kept, volume)

        tic = time.perf_counter()
        keeps = [None if m is None else (~m).astype(np.float32) for m in masks]
        started = [self.start(projector, b, k) for b, k in zip(images, keeps)]
        volumes, states = [v for v, _ in started], [s for _, s in started]
        if starts is not None:
            volumes = [np.array(v, dtype=np.float32) for v in starts]
        wall_s = time.perf_counter() - tic
        record(0, volumes, wall_s)
        report(0, volumes)
        iteration, out_of_time = 0, False
        while iteration < p.iterations:
            tic = time.perf_counter()
            volumes = [self.iterate(projector, v, b, s) for v, b, s in zip(volumes, images, states)]
            wall_s += time.perf_counter() - tic
            iteration += 1
            out_of_time = p.time_budget_s is not None and wall_s >= p.time_budget_s
            record(iteration, volumes, wall_s)
            stopped = masks[0] is not None and stopping.should_stop
            last = iteration == p.iterations or out_of_time or stopped
            if iteration % p.eval_every == 0 or last:
                report(iteration, volumes)
            if progress is not None:
                progress(iteration, p.iterations)
            if last:
                break
        if progress is not None and iteration < p.iterations:
            progress(p.iterations, p.iterations)
        if masks[0] is None:  # every pixel fitted: the last iterate is returned, no copy kept on the way
            best[:], stopping.best_iteration = volumes, iteration
        chosen = stopping.best_iteration
        if chosen not in scored:  # the returned iterate, scored at its own iteration
            report(chosen, best)
        history = pd.DataFrame(rows, columns=["instant", "iteration", "wall_s", "residual", "heldout_error"])
        return Solved(best, history, iteration, p.iterations, chosen,
                      stopping.best_error if masks[0] is not None else math.nan, out_of_time, first_iteration)


def on_eval_grid(volumes: list[np.ndarray], projector: ShiftAddProjector, problem: Problem) -> np.ndarray:
    """Volumes on the projector's grid resampled to the eval grid: (instants, nz, ny, nx) float32."""
    return np.stack([resample(v, projector.grid, problem.eval_grid) for v in volumes])


@dataclass
class Solved:
    """What one lockstep run of :meth:`ClassicalMethod.solve` returns: the chosen iterate of every instant (on
    the projector's grid), the history, iterations run and the most allowed, the chosen one (counted from the
    run's start), its mean held-out error (NaN without held-out pixels), whether the time budget stopped it, the
    first iteration's number."""

    volumes: list[np.ndarray]
    history: pd.DataFrame
    iterations: int
    max_iterations: int
    best_iteration: int
    heldout_error: float
    out_of_time: bool
    first_iteration: int = 0

    def info(self, projector: ShiftAddProjector) -> dict[str, Any]:
        """The ``Reconstruction.info`` of a classical method that ran this once."""
        return {
            "recon_shape": list(projector.shape),
            "recon_spacing_um": list(projector.grid.spacing_um),
            "psf_sigma_px": projector.psf_sigma_px,
            "stopped_by_time_budget": self.out_of_time,
            "stopped_by_heldout_pixels": self.iterations < self.max_iterations and not self.out_of_time,
            "best_iteration": self.best_iteration,
            "heldout_error": self.heldout_error,
        }
