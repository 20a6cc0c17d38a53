"""Three-component displacement of point-like features by 3-D normalised cross-correlation.

Where the tagged pattern has point-like features (crossings of two beamlet
families, beamlet ends inside the volume), a small cube of the volume at one
instant around each feature is matched (scikit-image ``match_template``,
normalised cross-correlation in 3-D) against a larger cube of the next
instant; the correlation peak is refined per axis by the 3-point Gaussian fit
of :mod:`bench.core.correlation`. This gives all three displacement components,
including the depth component w that slice-wise correlation cannot see.

Sizes are physical: the template's half side and the search radius are
multiples of the beamlet FWHM, so the same settings work on any grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd
from skimage.feature import match_template

from bench.core.errors import ParameterError
from bench.core.problem import EvalGrid
from bench.core.correlation import subvoxel_offset

# A search window with less than this fraction of the template's variance energy is not correlated.
EMPTY_WINDOW = 1e-2


@dataclass(frozen=True)
class FeatureSettings:
    """Cube sizes in beamlet FWHMs and the correlation threshold of an accepted match."""

    half_cube_fwhm: float = 1.5
    """Half side of the template cube around a feature, in FWHMs."""
    search_fwhm: float = 3.0
    """Largest displacement searched along each axis, in FWHMs."""
    min_peak: float = 0.5
    """Lowest normalised correlation of an accepted match."""

    def __post_init__(self) -> None:
        if not (self.half_cube_fwhm > 0 and self.search_fwhm > 0 and math.isfinite(self.search_fwhm)):
            raise ParameterError("displacement3d: half_cube_fwhm and search_fwhm must be positive numbers of FWHMs")
        if not 0 <= self.min_peak <= 1:
            raise ParameterError(f"displacement3d.min_peak must lie in [0, 1], not {self.min_peak}")


def _index(grid: EvalGrid, point_um: np.ndarray) -> np.ndarray:
    """Nearest voxel (k, j, i) of a point (x, y, z) µm."""
    out = []
    for axis, value in zip("zyx", point_um[::-1]):
        centres = grid.axis_um(axis)
        out.append(int(np.argmin(np.abs(centres - value))))
    return np.array(out)


def _window_sums(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Sums of ``values`` over every window of ``shape`` (valid positions), by a summed-area table."""
    table = np.pad(values, [(1, 0)] * values.ndim)
    for axis in range(values.ndim):
        table = np.cumsum(table, axis=axis)
    out = table
    for axis, n in enumerate(shape):
        upper = [slice(None)] * values.ndim
        lower = [slice(None)] * values.ndim
        upper[axis], lower[axis] = slice(n, None), slice(None, -n)
        out = out[tuple(upper)] - out[tuple(lower)]
    return out


def match_feature(volume_0: np.ndarray, volume_1: np.ndarray, centre: np.ndarray, half: np.ndarray,
                  search: np.ndarray) -> tuple[np.ndarray, float]:
    """Displacement (dz, dy, dx) in voxels of the cube ±``half`` at ``centre`` from ``volume_0`` to
    ``volume_1``, searched ±``search`` voxels, and the correlation peak; NaN when the cube leaves the volume."""
    shape = np.array(volume_0.shape)
    lo, hi = centre - half, centre + half + 1
    if np.any(lo < 0) or np.any(hi > shape):
        return np.full(3, np.nan), math.nan
    template = volume_0[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)
    s_lo, s_hi = np.maximum(lo - search, 0), np.minimum(hi + search, shape)
    region = volume_1[s_lo[0]:s_hi[0], s_lo[1]:s_hi[1], s_lo[2]:s_hi[2]].astype(np.float32)
    if template.std() == 0 or region.std() == 0:
        return np.full(3, np.nan), math.nan
    corr = match_template(region, template)
    # Offsets whose window is (nearly) empty have an undefined correlation (scikit-image divides by ~0 there).
    energy = _window_sums(region.astype(np.float64) ** 2, template.shape) - \
        _window_sums(region.astype(np.float64), template.shape) ** 2 / template.size
    corr = np.where(energy > EMPTY_WINDOW * float(((template - template.mean()) ** 2).sum()), corr, -1.0)
    peak = np.array(np.unravel_index(int(np.argmax(corr)), corr.shape))
    shift = peak.astype(float)
    for axis in range(3):
        if 0 < peak[axis] < corr.shape[axis] - 1:
            around = [tuple(np.where(np.arange(3) == axis, peak + d, peak)) for d in (-1, 0, 1)]
            shift[axis] += subvoxel_offset(*(float(corr[i]) for i in around))
    return shift - (lo - s_lo), float(corr[tuple(peak)])


def feature_displacements(volume_0: np.ndarray, volume_1: np.ndarray, grid: EvalGrid, features_um: np.ndarray,
                          fwhm_um: float, settings: FeatureSettings = FeatureSettings(),
                          true_displacement_um: Callable[[np.ndarray], np.ndarray] | None = None) -> pd.DataFrame:
    """Per feature (N, 3) µm: measured displacement (µm, 3 components), peak, validity and the true one."""
    spacing = np.array(grid.spacing_um[::-1])  # (dz, dy, dx)
    half = np.maximum(np.ceil(settings.half_cube_fwhm * fwhm_um / spacing).astype(int), 1)
    search = np.maximum(np.ceil(settings.search_fwhm * fwhm_um / spacing).astype(int), 1)
    rows = []
    for n, point in enumerate(np.asarray(features_um, dtype=float)):
        shift, peak = match_feature(volume_0, volume_1, _index(grid, point), half, search)
        d = shift[::-1] * spacing[::-1]  # (dx, dy, dz) µm
        on_edge = np.any(np.abs(shift) >= search - 0.5)
        rows.append({"feature": n, "x_um": point[0], "y_um": point[1], "z_um": point[2],
                     "dx_um": d[0], "dy_um": d[1], "dz_um": d[2], "peak": peak,
                     "valid": bool(np.isfinite(peak) and peak >= settings.min_peak and not on_edge)})
    table = pd.DataFrame(rows)
    if true_displacement_um is not None and len(table):
        truth = np.asarray(true_displacement_um(table[["x_um", "y_um", "z_um"]].to_numpy(float)))
        table["true_dx_um"], table["true_dy_um"], table["true_dz_um"] = truth[:, 0], truth[:, 1], truth[:, 2]
    return table


def feature_errors(table: pd.DataFrame) -> dict[str, float]:
    """RMS error of the 3-component displacement (µm) and of w alone, over valid features; rejected fraction."""
    nan = {"displacement3d_rms_um": math.nan, "displacement3d_w_rms_um": math.nan,
           "displacement3d_rejected_frac": 1.0 if len(table) else math.nan}
    if not len(table) or "true_dx_um" not in table:
        return nan
    valid = table[table["valid"]]
    out = {**nan, "displacement3d_rejected_frac": 1.0 - len(valid) / len(table)}
    if len(valid):
        error = valid[["dx_um", "dy_um", "dz_um"]].to_numpy() - valid[["true_dx_um", "true_dy_um", "true_dz_um"]].to_numpy()
        out["displacement3d_rms_um"] = float(np.sqrt(np.mean(np.sum(error**2, axis=1))))
        out["displacement3d_w_rms_um"] = float(np.sqrt(np.mean(error[:, 2] ** 2)))
    return out
