"""Beamlets found in a reconstruction alone, without the truth (real recordings, joint methods).

The z-mean of a volume, thresholded at half its maximum, gives one region
per beamlet (a Gaussian line's half-maximum contour lies at FWHM/2 from its
axis, so the region's equivalent diameter is the FWHM); each axis is then
fitted as a straight line through the intensity-weighted centroids of the
slices near it (tilted beamlets included).
"""

from __future__ import annotations

import numpy as np
from skimage.measure import label, regionprops

from bench.core.problem import Beamlet, EvalGrid

MIN_REGION_VOXELS = 2  # a single voxel above half the maximum of the z-mean is noise, not a beamlet
MIN_CONTRAST = 0.05  # (max − min) / max of the z-mean below which it holds no beamlet


def detect_beamlets(volume: np.ndarray, grid: EvalGrid) -> list[Beamlet]:
    """Straight beamlets (axis through the volume's middle depth) found in one volume (nz, ny, nx)."""
    mean = volume.mean(axis=0)
    if not np.isfinite(mean).all() or mean.max() <= 0 or mean.max() - mean.min() < MIN_CONTRAST * mean.max():
        return []  # no peak stands out of a flat z-mean (the constant baseline): no beamlet
    x, y, z = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    pitch = float(np.sqrt(grid.spacing_um[0] * grid.spacing_um[1]))
    beamlets = []
    for region in regionprops(label(mean > 0.5 * mean.max())):
        if region.area < MIN_REGION_VOXELS:
            continue
        fwhm = float(region.equivalent_diameter_area) * pitch
        row, col = region.centroid
        beamlets.append(fit_beamlet_axis(volume, x, y, z, float(np.interp(col, np.arange(len(x)), x)),
                                  float(np.interp(row, np.arange(len(y)), y)), fwhm))
    return beamlets


def fit_beamlet_axis(volume: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, x0: float, y0: float,
              fwhm: float, passes: int = 3) -> Beamlet:
    """The beamlet of ``volume`` (nz, ny, nx) near (x0, y0) µm at the middle depth, refined to the weighted
    line fit of its slice centroids within a FWHM of the axis (each pass recentres the slices' discs on the
    last fit, so a tilted axis is followed); ``x``, ``y``, ``z`` are the grid's axes in µm. Slices holding
    less than 10 % of the heaviest one's mass are left out; with fewer than two left the start is kept."""
    zc = 0.5 * (z[0] + z[-1])
    slope, centre = np.zeros(2), np.array([x0, y0])
    for _ in range(passes):
        ax, ay = centre[:, None] + slope[:, None] * (z - zc)[None, :]
        near = np.hypot(x[None, None, :] - ax[:, None, None], y[None, :, None] - ay[:, None, None]) <= fwhm
        weights = np.where(near, np.clip(volume, 0, None), 0.0)
        mass = weights.sum(axis=(1, 2))
        used = mass > 0.1 * mass.max() if mass.max() > 0 else np.zeros(len(z), dtype=bool)
        if used.sum() < 2:
            break
        cx = (weights.sum(axis=1) @ x)[used] / mass[used]
        cy = (weights.sum(axis=2) @ y)[used] / mass[used]
        fits = [np.polyfit(z[used] - zc, c, 1, w=np.sqrt(mass[used])) for c in (cx, cy)]
        slope, centre = np.array([f[0] for f in fits]), np.array([f[1] for f in fits])
    return Beamlet(x_um=float(centre[0]), y_um=float(centre[1]), fwhm_um=fwhm,
                   tilt_deg=float(np.degrees(np.arctan(np.hypot(*slope)))),
                   azimuth_deg=float(np.degrees(np.arctan2(slope[1], slope[0]))), z_range_um=(float(z[0]), float(z[-1])))
