"""Line profiles through a beamlet and their full width at half maximum (thesis §3.3, Fig. 4.9).

A profile runs along x (streamwise) at fixed y and z through the centre of one
beamlet; the FWHM is the distance between the two half-maximum crossings
either side of the peak, each located by linear interpolation between the
neighbouring samples. The peak height is refined by a Gaussian through the
three samples around the maximum: the sampled maximum of a beamlet centred
between two voxels is up to 5 % low on a 24 µm grid, which would widen the
FWHM by as much.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import ndimage

from bench.core.problem import Beamlet, EvalGrid
from bench.core.truth import Truth

# Thesis Fig. 4.9: FWHM at three depth planes.
PROFILE_Z_UM = (-700.0, 0.0, 700.0)
# The normalisation of the profiles stored with each job (thesis figures).
PROFILE_NORMALISATION = "percentile"


def line_profile_x(volume: np.ndarray, grid: EvalGrid, *, y_um: float, z_um: float) -> tuple[np.ndarray, np.ndarray]:
    """Intensity along x at (``y_um``, ``z_um``), bilinear in y and z.

    Returns the voxel-centre x coordinates (µm) and the profile values; the
    values are NaN when (y, z) lies outside the grid's box.
    """
    x_um = grid.axis_um("x")
    iz, iy = grid.fractional_index("z", z_um), grid.fractional_index("y", y_um)
    nz, ny, nx = grid.shape
    if not (-0.5 <= iz <= nz - 0.5 and -0.5 <= iy <= ny - 0.5):
        return x_um, np.full(nx, np.nan)
    coords = np.stack([np.full(nx, iz), np.full(nx, iy), np.arange(nx, dtype=float)])
    values = ndimage.map_coordinates(volume, coords, output=np.float64, order=1, mode="nearest")
    return x_um, values


def line_profile_z(volume: np.ndarray, grid: EvalGrid, centre_um) -> tuple[np.ndarray, np.ndarray]:
    """Intensity along z through the line ``centre_um(z_um (n,)) -> (x_um (n,), y_um (n,))``, bilinear in x, y.

    Returns the slice-centre z coordinates (µm) and the values (0 outside the box laterally).
    """
    z_um = grid.axis_um("z")
    x_um, y_um = centre_um(z_um)
    coords = np.stack([np.arange(len(z_um), dtype=float), grid.fractional_index("y", y_um),
                       grid.fractional_index("x", x_um)])
    return z_um, ndimage.map_coordinates(volume, coords, output=np.float64, order=1, mode="constant", cval=0.0)


def peak_height(values: np.ndarray, peak: int) -> float:
    """Height of the maximum near sample ``peak``: the vertex of a Gaussian through
    the three samples around it (exact for a Gaussian), else the sample itself."""
    if 0 < peak < len(values) - 1 and np.min(values[peak - 1 : peak + 2]) > 0:
        minus, centre, plus = np.log(values[peak - 1 : peak + 2])
        curvature = minus - 2 * centre + plus
        if curvature < 0:
            return float(np.exp(centre - (minus - plus) ** 2 / (8 * curvature)))
    return float(values[peak])


def half_maximum_width(x_um: np.ndarray, values: np.ndarray, peak: int) -> float:
    """Full width at half of the peak near sample ``peak``, µm; NaN if a side never falls to half.

    The half level is half the :func:`peak_height` above zero (profiles are
    normalised so that the background is 0).
    """
    half = peak_height(values, peak) / 2
    if not half > 0:
        return math.nan
    below = values <= half
    left = np.flatnonzero(below[:peak])
    right = np.flatnonzero(below[peak + 1 :])
    if left.size == 0 or right.size == 0:
        return math.nan
    i, j = left[-1], peak + 1 + right[0]
    x_left = np.interp(half, [values[i], values[i + 1]], [x_um[i], x_um[i + 1]])
    # np.interp needs increasing sample points: the right flank falls.
    x_right = np.interp(half, [values[j], values[j - 1]], [x_um[j], x_um[j - 1]])
    return float(x_right - x_left)


def peak_near(x_um: np.ndarray, values: np.ndarray, centre_um: float, half_window_um: float) -> int | None:
    """Index of the largest finite value within ``centre_um ± half_window_um``, None if there is none."""
    inside = np.flatnonzero((np.abs(x_um - centre_um) <= half_window_um) & np.isfinite(values))
    if inside.size == 0:
        return None
    return int(inside[np.argmax(values[inside])])


def profile_fwhm(x_um: np.ndarray, values: np.ndarray, beamlet: Beamlet, *, search_fwhm: float = 1.5) -> float:
    """FWHM (µm) of the peak of ``values`` within ±``search_fwhm``·FWHM of the beamlet's nominal x."""
    peak = peak_near(x_um, values, beamlet.x_um, search_fwhm * beamlet.fwhm_um)
    return math.nan if peak is None else half_maximum_width(x_um, values, peak)


def beamlet_at(truth: Truth, beamlet: Beamlet, instant: int, z_um: float) -> Beamlet:
    """The beamlet's centre at depth ``z_um`` and ``instant`` (its axis at t₀, ``Beamlet.centre_um``, advected
    by the true flow when known), as an untilted :class:`Beamlet` through that point."""
    x, y = beamlet.centre_um(z_um)
    if instant == 0 or truth.flow_map is None:
        return Beamlet(x, y, beamlet.fwhm_um)
    d = truth.displacement_um(np.array([[x, y, z_um]]), 0, instant)[0]
    return Beamlet(x + float(d[0]), y + float(d[1]), beamlet.fwhm_um)


def central_beamlet(beamlets: tuple[Beamlet, ...]) -> Beamlet | None:
    """The beamlet nearest the optical axis (ties: smallest y, then x); None if there are none."""
    if not beamlets:
        return None
    return min(beamlets, key=lambda b: (round(math.hypot(b.x_um, b.y_um), 6), b.y_um, b.x_um))


def beamlet_profiles(
    v: np.ndarray, t: np.ndarray | None, truth: Truth, grid: EvalGrid, instant: int = 0, *,
    z_um: tuple[float, ...] = PROFILE_Z_UM,
) -> pd.DataFrame:
    """x-profiles of a normalised reconstruction ``v`` and truth ``t`` through the central beamlet.

    Returns a tidy table with columns ``z_um``, ``x_um``, ``recon`` and
    ``truth`` (NaN without ground truth); empty when the problem has no beamlets.
    """
    beamlet = central_beamlet(truth.beamlets)
    if beamlet is None:
        return pd.DataFrame(columns=["z_um", "x_um", "recon", "truth"])
    tables = []
    for z in z_um:
        y_um = beamlet_at(truth, beamlet, instant, z).y_um
        x, recon = line_profile_x(v, grid, y_um=y_um, z_um=z)
        true = line_profile_x(t, grid, y_um=y_um, z_um=z)[1] if t is not None else np.nan
        tables.append(pd.DataFrame({"z_um": z, "x_um": x, "recon": recon, "truth": true}))
    return pd.concat(tables, ignore_index=True)
