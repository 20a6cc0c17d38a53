"""Motion-tracking enhancement (MTE) of a classical method: the motion between instants fed back into the
reconstruction of each (after Novara, Batenburg & Scarano 2010, Meas. Sci. Technol. 21 035401).

Round 1 reconstructs every instant on its own (the classical frame,
:meth:`bench.recon.classical.ClassicalMethod.solve`, held-out stopping
included). Then, from the reconstructions alone:

1. **Motion.** The beamlets are found in instant i
   (:func:`bench.core.beamlet_detection.detect_beamlets`) and the slice-wise
   correlation (:func:`bench.core.correlation.beamlet_displacements`)
   measures (dx, dy) of every beamlet and z-slice from i to i + 1, on the
   eval grid, in the slices where the reconstruction holds the beamlet.
   :func:`displacement_field` makes a smooth field of them: per beamlet, the
   valid slices interpolated linearly along z (the end values held beyond);
   laterally, in every slice, the inverse-distance mean of the beamlets'
   values, weight 1/(r² + h²)² at distance r from each beamlet's axis, h the
   lateral voxel pitch (so a beamlet's axis keeps its own value: a neighbour
   500 µm away weighs < 10⁻³ of it on 24 µm voxels). dz = 0: a line along
   z carries no pattern along itself, so slice-wise correlation does not
   measure w.
2. **Warp.** Instant i + 1 is carried back onto instant i by the backward map
   E(X) = E_{i+1}(X + d(X)), exact for a field Eulerian at t_i; instant i is
   carried onto i + 1 by E(X) = E_i(Y) with Y = X − d(Y), found by
   ``inverse_iterations`` fixed-point steps from Y = X − d(X) (0 steps: the
   plain X − d(X), whose error is d(X) − d(X − d), about (d·∇)d). Trilinear,
   the nearest voxel beyond the box.
3. **Combine.** Each instant's next start is the mean of its own
   reconstruction and its neighbours' warped onto it: the tags are assumed
   conserved along their paths (no decay; diffusion between instants, a
   FWHM change of about 3 % in the ``lab`` preset, is averaged in).

Rounds 2 … ``rounds`` run the classical frame again from those starts, each
with its own held-out stopping; the motion is estimated after every round and
the last round's volumes and field are returned
(``Reconstruction.displacement_um``, on the eval grid). A class using this
mixes :class:`MotionTracking` before a classical update and has ``rounds`` and
``inverse_iterations`` in its parameters.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import pandas as pd
from scipy import ndimage

from bench.core.beamlet_detection import detect_beamlets
from bench.core.correlation import CorrelationSettings, beamlet_displacements
from bench.core.motion import resample_displacement
from bench.core.plugins import MonitorCallback
from bench.core.problem import Beamlet, EvalGrid, Problem, Reconstruction
from bench.recon.classical import ClassicalMethod, on_eval_grid


def displacement_field(table: pd.DataFrame, beamlets: list[Beamlet], grid: EvalGrid) -> np.ndarray:
    """A smooth field (nz, ny, nx, 3) float32 µm on ``grid`` from the valid slices of a correlation ``table``
    (``beamlet``, ``z_um``, ``dx_um``, ``dy_um``, ``valid``, ``has_beamlet``) of ``beamlets`` (module
    docstring, step 1); zero where no beamlet has two valid slices."""
    z, x, y = grid.axis_um("z"), grid.axis_um("x"), grid.axis_um("y")
    field = np.zeros((*grid.shape, 3), dtype=np.float32)
    used = table[table["valid"] & table["has_beamlet"]]
    profiles, axes = [], []
    for b, rows in used.groupby("beamlet"):
        if len(rows) < 2:
            continue
        rows = rows.sort_values("z_um")
        profiles.append([np.interp(z, rows["z_um"], rows[c]) for c in ("dx_um", "dy_um")])
        axes.append(np.stack(beamlets[int(b)].centre_um(z), axis=-1))  # (nz, 2)
    if not profiles:
        return field
    profiles, axes = np.asarray(profiles), np.asarray(axes)  # (b, 2, nz), (b, nz, 2)
    soft = float(np.mean(grid.spacing_um[:2])) ** 2
    for k in range(len(z)):
        r2 = (x[None, None, :] - axes[:, k, 0, None, None]) ** 2 + (y[None, :, None] - axes[:, k, 1, None, None]) ** 2
        weights = 1.0 / (r2 + soft) ** 2  # (b, ny, nx)
        weights /= weights.sum(axis=0)
        field[k, :, :, :2] = np.einsum("byx,bc->yxc", weights, profiles[:, :, k])
    return field


def estimate_motion(volumes: np.ndarray, grid: EvalGrid, times_s: np.ndarray,
                    settings: CorrelationSettings = CorrelationSettings()) -> tuple[np.ndarray, pd.DataFrame]:
    """The field (pairs, nz, ny, nx, 3) float32 µm of every consecutive pair of ``volumes`` (instants, nz, ny,
    nx) on ``grid``, and the correlation tables (with a ``pair`` column), from the volumes alone."""
    fields, tables = [], []
    for i in range(len(volumes) - 1):
        beamlets = detect_beamlets(volumes[i], grid)
        if not beamlets:
            fields.append(np.zeros((*grid.shape, 3), dtype=np.float32))
            continue
        table = beamlet_displacements(volumes[i], volumes[i + 1], grid, beamlets, float(times_s[i + 1] - times_s[i]),
                                      settings, truth_t0=volumes[i])
        fields.append(displacement_field(table, beamlets, grid))
        tables.append(table.assign(pair=i))
    return np.stack(fields), (pd.concat(tables, ignore_index=True) if tables else pd.DataFrame())


def _sample(volume: np.ndarray, grid: EvalGrid, points_um: np.ndarray) -> np.ndarray:
    """``volume`` on ``grid`` interpolated trilinearly at ``points_um`` (..., 3) (x, y, z) µm, nearest beyond."""
    return ndimage.map_coordinates(volume, grid.voxel_coordinates(points_um), order=1,
                                   mode="nearest").astype(np.float32)


def warp_back(later: np.ndarray, field: np.ndarray, grid: EvalGrid) -> np.ndarray:
    """Instant i + 1's volume carried back onto instant i: E(X) = E_{i+1}(X + d(X)); ``field`` (nz, ny, nx, 3)
    µm on ``grid``, Eulerian at t_i. Computed in z blocks (:meth:`EvalGrid.z_blocks`), so that the sample
    points never exist for the whole grid at once."""
    out = np.empty(grid.shape, dtype=np.float32)
    for block in grid.z_blocks():
        out[block] = _sample(later, grid, grid.points_um(block) + field[block])
    return out


def warp_forward(earlier: np.ndarray, field: np.ndarray, grid: EvalGrid, inverse_iterations: int) -> np.ndarray:
    """Instant i's volume carried onto instant i + 1: E(X) = E_i(Y), Y = X − d(Y) after ``inverse_iterations``
    fixed-point steps from Y = X − d(X); in z blocks, as :func:`warp_back`."""
    components = [np.ascontiguousarray(field[..., c]) for c in range(3)]
    out = np.empty(grid.shape, dtype=np.float32)
    for block in grid.z_blocks():
        points = grid.points_um(block)
        source = points - field[block]
        for _ in range(inverse_iterations):
            source = points - np.stack([_sample(c, grid, source) for c in components], axis=-1)
        out[block] = _sample(earlier, grid, source)
    return out


def combined_starts(volumes: list[np.ndarray], fields: list[np.ndarray], grid: EvalGrid,
                    inverse_iterations: int) -> list[np.ndarray]:
    """Each instant's mean with its neighbours warped onto it (``fields[i]``: pair i → i + 1 on ``grid``)."""
    starts = []
    for i, own in enumerate(volumes):
        members = [own]
        if i + 1 < len(volumes):
            members.append(warp_back(volumes[i + 1], fields[i], grid))
        if i > 0:
            members.append(warp_forward(volumes[i - 1], fields[i - 1], grid, inverse_iterations))
        starts.append(np.mean(members, axis=0).astype(np.float32))
    return starts


class MotionTracking(ClassicalMethod):
    """The MTE rounds (module docstring) around a classical update; mix it in before the update's class."""

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        p = self.params
        projector = self.projector(problem)
        images, masks = self.fitting_data(problem, projector)
        grid = problem.eval_grid
        starts, first, histories, rounds = None, 0, [], []
        field = None
        for r in range(p.rounds):
            def round_progress(done: int, total: int, r: int = r) -> None:
                if progress is not None:
                    progress(r * total + done, p.rounds * total)

            solved = self.solve(problem, projector, images, masks, starts, first, round_progress, monitor)
            histories.append(solved.history.assign(round=r + 1))
            volumes = on_eval_grid(solved.volumes, projector, problem)
            previous, (field, table) = field, estimate_motion(volumes, grid, problem.times_s)
            rounds.append({
                "round": r + 1, "best_iteration": first + solved.best_iteration, "iterations": solved.iterations,
                "heldout_error": solved.heldout_error,
                "valid_slices": float(table["valid"].mean()) if len(table) else 0.0,
                "field_change_um": (float(np.sqrt(np.mean((field - previous) ** 2))) if previous is not None
                                    else float("nan")),
            })
            first += solved.iterations + 1
            if r + 1 < p.rounds:
                on_projector = [resample_displacement(f, projector.grid) for f in field]
                starts = combined_starts(solved.volumes, on_projector, projector.grid, p.inverse_iterations)
        return Reconstruction(
            volumes=volumes, history=pd.concat(histories, ignore_index=True), iterations=first - p.rounds,
            device="cpu", info={**solved.info(projector), "best_iteration": rounds[-1]["best_iteration"],
                                "rounds": rounds},
            displacement_um=field.astype(np.float32),
        )
