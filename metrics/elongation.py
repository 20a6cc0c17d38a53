"""Axial elongation: how much longer the reconstructed beamlets are than the true ones (limited-angle smear).

The FIMic sees the volume within about ±11.5°, so features smear along z.
For beamlets whose ends lie inside the volume (more than one FWHM from its
z faces), the half-maximum extent along z of the truth's profile through its
centre line (advected by the true flow at t₁) is the true length; the
reconstruction is measured along its OWN axis, fitted to it near the true
beamlet (:func:`bench.core.beamlet_detection.fit_beamlet_axis`): on a tilted beamlet
a z-smear is a slab along z, which the true, tilted line leaves after a short
run (so it would score a fair length), while its own axis runs through the
whole depth. Their difference is the elongation, µm (its magnitude, the axial
length error, is the headline figure: a reconstruction may also come out
shorter than the truth). The peak variation is the coefficient of variation
of the reconstructed profile over the central 80 % of the truth's
half-maximum extent (0 for a uniform beamlet). Undefined (NaN) for beamlets
running through the whole volume.
"""

from __future__ import annotations

import math

import numpy as np

from bench.core.columns import Column
from bench.scoring.normalise import NormalisedMetric
from bench.core.beamlet_detection import fit_beamlet_axis
from bench.scoring.profiles import beamlet_at, line_profile_z
from bench.core.problem import Beamlet


def half_maximum_extent(z_um: np.ndarray, values: np.ndarray, *, edges_um: tuple[float, float] | None = None
                        ) -> tuple[float, float]:
    """(start, end) in µm of the run of ``values`` ≥ half its maximum around the peak, ends interpolated.

    Where the run reaches the first or last sample, that end is ``edges_um``
    (the box faces: the length is then a lower bound) or NaN when no edges are
    given; NaN for an empty profile.
    """
    peak = int(np.argmax(values))
    half = float(values[peak]) / 2
    if not half > 0:
        return math.nan, math.nan
    below = values < half
    left = np.flatnonzero(below[:peak])
    right = np.flatnonzero(below[peak + 1:])
    lo, hi = edges_um if edges_um is not None else (math.nan, math.nan)
    start, end = lo, hi
    if left.size:
        i = left[-1]
        start = float(np.interp(half, [values[i], values[i + 1]], [z_um[i], z_um[i + 1]]))
    if right.size:
        j = peak + 1 + right[0]
        end = float(np.interp(half, [values[j], values[j - 1]], [z_um[j], z_um[j - 1]]))
    return start, end


class Elongation(NormalisedMetric):
    """Half-maximum length along z of each finite beamlet, along its own axis, against the truth's; peak
    variation along it."""

    name = "elongation"
    description = "axial half-maximum length of finite beamlets against the truth's (µm); peak variation along them"
    outputs = (
        Column("axial_length_error_um", "axial length error", "µm", "lower", headline=True, nan_ok=True,
               digits=".0f", short="axial err."),
        Column("elongation_um", "axial elongation (signed)", "µm", "none", nan_ok=True, digits=".0f"),
        Column("axial_length_um", "axial half-max length", "µm", "none", nan_ok=True, digits=".0f"),
        Column("axial_length_truth_um", "axial half-max length of the truth", "µm", "none", nan_ok=True,
               digits=".0f"),
        Column("peak_variation", "peak variation along the beamlet", "", "lower", nan_ok=True, digits=".3f"),
    )

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        nan = {c.name: math.nan for c in self.outputs}
        truth, grid = scoring.truth, scoring.grid
        z_range = truth.z_range_um
        (_, _), (_, _), (z_lo, z_hi) = grid.bounds_um
        if not truth.beamlets or z_range is None or not (
                z_range[0] > z_lo + truth.fwhm_um and z_range[1] < z_hi - truth.fwhm_um):
            return nan
        x_um, y_um, z_axis = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
        z_mid = 0.5 * (z_axis[0] + z_axis[-1])
        lengths, true_lengths, variations = [], [], []
        for beamlet in truth.beamlets:
            def centre(z_um: np.ndarray, b: Beamlet = beamlet) -> tuple[np.ndarray, np.ndarray]:
                moved = [beamlet_at(truth, b, instant, float(z)) for z in z_um]
                return np.array([m.x_um for m in moved]), np.array([m.y_um for m in moved])

            start = beamlet_at(truth, beamlet, instant, z_mid)
            own = fit_beamlet_axis(v, x_um, y_um, z_axis, start.x_um, start.y_um, beamlet.fwhm_um)
            z_um, recon = line_profile_z(v, grid, own.centre_um)
            _, true = line_profile_z(t, grid, centre)
            r0, r1 = half_maximum_extent(z_um, recon, edges_um=(z_lo, z_hi))
            t0, t1 = half_maximum_extent(z_um, true)
            lengths.append(r1 - r0)
            true_lengths.append(t1 - t0)
            inner = (z_um >= t0 + 0.1 * (t1 - t0)) & (z_um <= t1 - 0.1 * (t1 - t0))
            mean = float(recon[inner].mean()) if inner.any() else math.nan
            variations.append(float(recon[inner].std()) / mean if mean > 0 else math.nan)
        if not np.isfinite(true_lengths).any() or not np.isfinite(lengths).any():
            return nan
        length, true_length = float(np.nanmean(lengths)), float(np.nanmean(true_lengths))
        return {
            "axial_length_error_um": abs(length - true_length),
            "elongation_um": length - true_length,
            "axial_length_um": length,
            "axial_length_truth_um": true_length,
            "peak_variation": float(np.nanmean(variations)),
        }
