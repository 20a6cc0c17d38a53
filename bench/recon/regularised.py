"""Frame of the held-out-stopped classical methods (TV, CGLS, OSEM, SIRT) whose solvers come from PyLops/PyProximal.

Like :class:`bench.recon.classical.ClassicalMethod`, every instant is
reconstructed on the projector's grid, the instants in lockstep, and the
iterates are resampled to the eval grid for the engine's monitor. Unlike it,
the iteration count (and any weight, e.g. TV's λ) is chosen from the images
alone by the held-out-pixel rule of :mod:`bench.recon.holdout`: the solver
fits the kept pixels, the frame scores its prediction of the held-out ones
after each iteration, stops once ``patience`` iterations brought no lower
held-out error averaged over the instants and returns the iterate with the
lowest: one iteration for all instants, as ClassicalMethod does, so the
velocity compares instants reconstructed alike.

A method supplies :meth:`HeldOutMethod.solver`, an object with ``step()``,
``volume`` (the current iterate, (nz, ny, nx) float32) and ``projection()``
(A·volume on all pixels, from the solver's own work where it can; a solver
whose own work projects only some views exactly, OSEM's, names them in
``scored_views`` and returns those views, and the scores cover them), and may
list weights to try in :meth:`HeldOutMethod.candidates`; each candidate is
run in turn (iterations counted across candidates, so the history and
``time_budget_s`` cover the whole search), and the first candidate whose best
iterate's mean held-out error lies within ``weight_tolerance`` of the lowest
wins (candidates are listed weakest regularisation first). ``info["best_iteration"]``
counts from that candidate's start.

History columns: ``instant``, ``iteration`` (over all candidates; 0 = the
start of the first), ``wall_s``, ``residual`` (‖b − A·x‖/‖b‖ over all
pixels, or over ``scored_views``), ``heldout_error`` (:func:`bench.recon.holdout.heldout_error`),
``weight`` (the candidate, NaN when the method has none), ``heldout_above_noise``
(:func:`bench.recon.holdout.above_noise` of the held-out error and the
instant's noise floor; NaN unless ``holdout_above_noise``, when it is the
score the rule reads). The last iterate handed to the monitor is the
returned one: the best of the chosen candidate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
import pandas as pd

from bench.core.errors import ParameterError
from bench.core.plugins import MonitorCallback
from bench.core.problem import Problem, Reconstruction
from bench.recon.classical import ClassicalMethod, ClassicalParams, resample
from bench.recon.holdout import EarlyStopping, above_noise, heldout_error, heldout_noise_floor
from bench.recon.projector import ShiftAddProjector


@dataclass(frozen=True)
class HeldOutParams(ClassicalParams):
    """The classical settings, held-out rule (and its 1 % tolerance) included; ``iterations`` is the most a
    candidate may run."""

    weight_tolerance: float = 0.0
    """Relative held-out error within which a candidate weight listed earlier (weaker) counts as good as the
    best and is preferred (0: the lowest error wins; methods without weights ignore it)."""

    holdout_above_noise: bool = False
    """Apply ``holdout_tolerance`` (and ``weight_tolerance``) to the held-out error above the images' noise
    floor, √(E² − ν²) (:func:`bench.recon.holdout.heldout_noise_floor`), rather than to E itself."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.weight_tolerance) and 0 <= self.weight_tolerance < 1):
            raise ParameterError(f"weight_tolerance must lie in [0, 1), not {self.weight_tolerance}")


class Solver(Protocol):
    volume: np.ndarray
    # A solver may also hold ``scored_views``, the indices of the views ``projection()`` returns (absent: all).

    def step(self) -> None: ...

    def projection(self) -> np.ndarray: ...


class _Track:
    """One instant's run of one candidate: its solver and the images and held-out mask it is scored on."""

    def __init__(self, solver: Solver, images: np.ndarray, mask: np.ndarray | None, with_noise_floor: bool
                 ) -> None:
        views = getattr(solver, "scored_views", None)
        if views is not None:
            images = images[views]
            mask = None if mask is None else mask[views]
        self.solver, self.images, self.mask = solver, images, mask
        self.norm = math.sqrt(np.square(images, dtype=np.float64).sum())
        # The noise floor of the held-out pixels of the views scored (all, or OSEM's first subset).
        self.noise_floor = heldout_noise_floor(images, mask) if with_noise_floor and mask is not None else None

    def score(self) -> dict[str, float]:
        projection = self.solver.projection()
        error = heldout_error(projection, self.images, self.mask) if self.mask is not None else math.nan
        diff = math.sqrt(np.square(self.images - projection, dtype=np.float64).sum())
        excess = above_noise(error, self.noise_floor) if self.noise_floor is not None else math.nan
        return {"residual": diff / self.norm if self.norm > 0 else diff, "heldout_error": error,
                "heldout_above_noise": excess}


def _weakest_within(results: list[tuple[float, list[np.ndarray], float | None, int]], tolerance: float
                    ) -> tuple[float, list[np.ndarray], float | None, int]:
    """The first candidate (the weakest regularisation) whose best held-out error lies within ``tolerance``
    (relative) of the lowest: as along the iterations, the sharper of two reconstructions the held-out pixels
    cannot tell apart."""
    lowest = min(r[0] for r in results)
    return next(r for r in results if r[0] <= lowest * (1 + tolerance))


class HeldOutMethod(ClassicalMethod):
    """A classical method run by a library solver and stopped by held-out pixels (module docstring)."""

    Params = HeldOutParams

    def candidates(self) -> list[float | None]:
        """Weights to choose from by held-out error, weakest regularisation first (None: the method has none)."""
        return [None]

    def solver(self, projector: ShiftAddProjector, images: np.ndarray, weights: np.ndarray | None,
               candidate: float | None) -> Solver:
        """A started solver fitting ``images`` (n_views, h, w) with pixel ``weights`` (0: held out; None: all 1)."""
        raise NotImplementedError

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        p = self.params
        projector = self.projector(problem)
        images, masks = self.fitting_data(problem, projector)
        candidates = self.candidates()
        criterion = "heldout_above_noise" if p.holdout_above_noise else "heldout_error"
        rows: list[dict[str, Any]] = []
        total = p.iterations * len(candidates)

        def on_eval_grid(volumes: list[np.ndarray]) -> np.ndarray:
            return np.stack([resample(v, projector.grid, problem.eval_grid) for v in volumes])

        wall_s, iteration, out_of_time = 0.0, 0, False
        results: list[tuple[float, list[np.ndarray], float | None, int]] = []
        for candidate in candidates:
            tic = time.perf_counter()
            tracks = [_Track(self.solver(projector, b, None if m is None else (~m).astype(np.float32), candidate),
                             b, m, p.holdout_above_noise) for b, m in zip(images, masks)]
            stopping = EarlyStopping(p.patience, tolerance=p.holdout_tolerance)
            best: list[np.ndarray] = []
            local = 0
            while True:
                scores = [t.score() for t in tracks]
                mean_error = float(np.mean([s[criterion] for s in scores]))
                if masks[0] is None or stopping.update(local, mean_error):
                    best = [t.solver.volume.copy() for t in tracks]
                    stopping.best_iteration = local
                wall_s += time.perf_counter() - tic
                weight = math.nan if candidate is None else candidate
                rows += [{"instant": i, "iteration": iteration, "wall_s": wall_s, **s, "weight": weight}
                         for i, s in enumerate(scores)]
                # Like ClassicalMethod, at least one iteration: a budget spent on the setup still steps once.
                out_of_time = p.time_budget_s is not None and wall_s >= p.time_budget_s and local > 0
                stopped = masks[0] is not None and stopping.should_stop
                finished = local == p.iterations or stopped or out_of_time
                if monitor is not None and iteration % p.eval_every == 0 and not finished:
                    current = [t.solver.volume for t in tracks]
                    monitor(iteration, lambda current=current: on_eval_grid(current))
                if progress is not None:
                    progress(min(iteration, total), total)
                if finished:
                    break
                tic = time.perf_counter()
                for t in tracks:
                    t.solver.step()
                local += 1
                iteration += 1
            results.append((stopping.best_error if masks[0] is not None else 0.0, best, candidate,
                            stopping.best_iteration))
            iteration += 1
            if out_of_time:
                break
        error, volumes, chosen, best_iteration = _weakest_within(results, p.weight_tolerance)
        output = on_eval_grid(volumes)
        if monitor is not None:
            monitor(iteration - 1, output)
        if progress is not None:
            progress(total, total)
        return Reconstruction(
            volumes=output,
            history=pd.DataFrame(rows, columns=["instant", "iteration", "wall_s", "residual", "heldout_error",
                                                "weight", "heldout_above_noise"]),
            iterations=iteration - 1,
            device="cpu",
            info={
                "recon_shape": list(projector.shape),
                "recon_spacing_um": list(projector.grid.spacing_um),
                "psf_sigma_px": projector.psf_sigma_px,
                "stopped_by_time_budget": out_of_time,
                "weight": chosen,
                "best_iteration": best_iteration,
                "heldout_error": error,
                "heldout_criterion": criterion,
                "heldout_noise_floor": [t.noise_floor for t in tracks] if p.holdout_above_noise else None,
                "weights_tried": [c for _, _, c, _ in results],
            },
        )
