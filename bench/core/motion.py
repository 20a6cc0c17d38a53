"""A displacement field as a method reports it (``Reconstruction.displacement_um``): its grid and its samples.

The field of one pair of instants is an array (nz, ny, nx, 3) of (dx, dy, dz)
µm at the voxel centres of a grid spanning the eval grid's box, possibly
coarser; between the centres it is trilinear, beyond the outermost centres
it keeps the nearest centre's value.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage

from bench.core.problem import EvalGrid


class DisplacementError(ValueError):
    """A reported displacement field does not fit the contract."""


def check_displacement(field: Any, n_instants: int, grid: EvalGrid, method: str) -> np.ndarray:
    """``field`` if it is float32 (n_instants − 1, nz, ny, nx, 3) with 1 ≤ n ≤ the eval grid's voxels per axis
    and finite; otherwise a :class:`DisplacementError` naming ``method`` and the fix."""
    expected = f"float32 (n_instants − 1 = {n_instants - 1}, nz ≤ {grid.shape[0]}, ny ≤ {grid.shape[1]}, " \
               f"nx ≤ {grid.shape[2]}, 3)"
    if not isinstance(field, np.ndarray):
        raise DisplacementError(f"method {method} reported displacement_um as {type(field).__name__}; expected a "
                                f"numpy array {expected}")
    shape_ok = (field.ndim == 5 and field.shape[0] == n_instants - 1 and field.shape[4] == 3
                and all(1 <= n <= m for n, m in zip(field.shape[1:4], grid.shape)))
    if not shape_ok:
        raise DisplacementError(f"method {method} reported displacement_um of shape {field.shape}; expected {expected}")
    if field.dtype != np.float32:
        raise DisplacementError(f"method {method} reported displacement_um as {field.dtype}; expected {expected} "
                                "(use .astype(np.float32))")
    bad = int(np.count_nonzero(~np.isfinite(field)))
    if bad:
        raise DisplacementError(f"method {method} reported displacement_um with {bad} NaN or infinite values of "
                                f"{field.size}; every voxel needs a finite displacement")
    return field


def field_grid(field: np.ndarray, grid: EvalGrid) -> EvalGrid:
    """The grid of one pair's field (nz, ny, nx, 3) over the box of ``grid``."""
    return EvalGrid(tuple(int(n) for n in field.shape[:3]), grid.bounds_um)


def sample_displacement(field: np.ndarray, grid: EvalGrid, points_um: np.ndarray) -> np.ndarray:
    """The field (nz, ny, nx, 3) on ``grid``'s box interpolated trilinearly at ``points_um`` (N, 3) (x, y, z) µm,
    (N, 3) µm; a point beyond the outermost voxel centres takes the value at the nearest one."""
    index = field_grid(field, grid).voxel_coordinates(np.asarray(points_um, dtype=np.float64).reshape(-1, 3))
    return np.stack([ndimage.map_coordinates(field[..., c].astype(np.float64), index, order=1, mode="nearest")
                     for c in range(3)], axis=-1)


def resample_displacement(field: np.ndarray, grid: EvalGrid) -> np.ndarray:
    """One pair's field (nz, ny, nx, 3) over ``grid``'s box, sampled at ``grid``'s voxel centres:
    (gz, gy, gx, 3) float32 µm."""
    out = np.empty((*grid.shape, 3), dtype=np.float32)
    for block in grid.z_blocks():  # block by block: the points of a paper-size grid alone are 2.6 GB
        points = grid.points_um(block)
        out[block] = sample_displacement(field, grid, points.reshape(-1, 3)).reshape(points.shape)
    return out
