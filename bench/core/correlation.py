"""Beamlet displacement by slice-wise normalised cross-correlation (thesis §4.5), without the truth.

Two passes per z-slice, as multi-pass PIV does, with every size set in µm or
in beamlet FWHM so that the same settings hold on any eval grid:

1. Coarse: the t₀ slice, binned to a pitch of half a FWHM and kept only
   around the beamlets, is cross-correlated with the whole binned t₁ slice at
   every shift that overlaps: no margin that the flow could exceed. A slice
   whose estimate jumps by more than half the beamlet spacing from the median
   of the slices within ±1 FWHM in z (a match with the wrong beamlets) takes
   that median instead.
2. Fine: per beamlet, a square window of the t₀ slice centred on it is
   matched (``TM_CCOEFF_NORMED``, built from OpenCV ``matchTemplate`` sums)
   within ``search_radius_fwhm`` of the coarse estimate. The window is never
   wider than the beamlet spacing less a FWHM, nor the radius more than half
   of that, so that no neighbour enters the match.

Windows reaching beyond the volume are padded and the padding is left out of
the fine correlation (masked NCC), so a beamlet near the edge keeps its full
search range and is not pulled inwards by the missing part of its image. The
correlation peak is refined to sub-voxel precision by a 3-point Gaussian fit
per axis (parabolic where the Gaussian fit is undefined); a peak on the border
of the correlation map cannot be refined and is flagged. The signal-to-noise
ratio is the peak ratio: highest correlation over the highest one outside a
neighbourhood of the peak of radius ``peak_exclusion_fwhm`` FWHM.

Sign convention: a displacement is the t₁ position minus the t₀ position, in
µm along +x and +y; velocity = displacement / Δt in µm/s.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np
import pandas as pd

from bench.core.errors import ParameterError
from bench.core.problem import Beamlet, EvalGrid

PRESENCE_LEVEL = 0.10
"""A slice has the beamlet where the truth near its centre exceeds this fraction of the truth's maximum."""
EMPTY_WINDOW = 1e-3
"""A window with less than this fraction of the template's variance is empty (correlation 0)."""
MIN_OVERLAP = 0.5
"""A shift is scored where at least this fraction of the template lies inside the volume at both instants."""


@dataclass(frozen=True)
class CorrelationSettings:
    """Correlation windows and rejection thresholds, in µm or in beamlet FWHM (grid independent).

    ``window_um``: width of the fine window (thesis: 64 voxels of the 256³
    grid = 384 µm), narrowed to the beamlet spacing minus one FWHM where the
    beamlets are closer. ``search_radius_fwhm``: how far the fine pass looks
    around the coarse estimate, narrowed to half the spacing minus half a FWHM.
    ``peak_exclusion_fwhm``: radius of the neighbourhood of the peak left out
    of the peak ratio. ``coarse_pitch_fwhm``: pixel pitch of the coarse pass.
    A slice is valid when the peak ≥ ``min_peak`` and the peak ratio ≥
    ``min_peak_ratio``, and the peak is not on the border of the map.
    """

    window_um: float = 384.0
    search_radius_fwhm: float = 1.5
    peak_exclusion_fwhm: float = 1.0
    coarse_pitch_fwhm: float = 0.5
    min_peak_ratio: float = 1.2
    min_peak: float = 0.3

    def __post_init__(self) -> None:
        if not self.window_um > 0:
            raise ParameterError(f"velocity.window_um must be > 0 µm, not {self.window_um}")
        if not self.peak_exclusion_fwhm > 0 or not self.search_radius_fwhm > self.peak_exclusion_fwhm:
            raise ParameterError(
                f"velocity needs 0 < peak_exclusion_fwhm < search_radius_fwhm (got {self.peak_exclusion_fwhm}, "
                f"{self.search_radius_fwhm}): the peak ratio looks for a second peak inside the search radius")
        if not self.coarse_pitch_fwhm > 0:
            raise ParameterError(f"velocity.coarse_pitch_fwhm must be > 0, not {self.coarse_pitch_fwhm}")
        if not self.min_peak_ratio >= 1 or not 0 <= self.min_peak <= 1:
            raise ParameterError(f"velocity.min_peak_ratio must be ≥ 1 and velocity.min_peak in [0, 1] "
                                 f"(got {self.min_peak_ratio}, {self.min_peak})")


def subvoxel_offset(minus: float, centre: float, plus: float) -> float:
    """Peak offset in (−½, ½) from three samples: Gaussian fit, parabolic fallback."""
    if min(minus, centre, plus) > 0:
        lm, lc, lp = np.log(minus), np.log(centre), np.log(plus)
        denominator = 2.0 * (lm - 2.0 * lc + lp)
        if denominator < 0:
            return float(np.clip((lm - lp) / denominator, -0.5, 0.5))
    denominator = 2.0 * (minus - 2.0 * centre + plus)
    return float(np.clip((minus - plus) / denominator, -0.5, 0.5)) if denominator < 0 else 0.0


def _peak(corr: np.ndarray) -> tuple[int, int, float, float, bool]:
    """Integer peak (row, col), its sub-voxel position (dy, dx) in map voxels, and whether it is on the border."""
    row, col = (int(i) for i in np.unravel_index(int(np.argmax(corr)), corr.shape))
    on_border = row in (0, corr.shape[0] - 1) or col in (0, corr.shape[1] - 1)
    dy, dx = float(row), float(col)
    if 0 < row < corr.shape[0] - 1:
        dy += subvoxel_offset(corr[row - 1, col], corr[row, col], corr[row + 1, col])
    if 0 < col < corr.shape[1] - 1:
        dx += subvoxel_offset(corr[row, col - 1], corr[row, col], corr[row, col + 1])
    return row, col, dy, dx, on_border


def _peak_ratio(corr: np.ndarray, row: int, col: int, exclusion: tuple[float, float]) -> float:
    """Highest correlation over the highest outside the ellipse of radii ``exclusion`` (rows, cols) voxels.

    Infinite when nothing outside the ellipse is positive.
    """
    r, c = np.ogrid[: corr.shape[0], : corr.shape[1]]
    outside = ((r - row) / exclusion[0]) ** 2 + ((c - col) / exclusion[1]) ** 2 > 1.0
    second = float(corr[outside].max()) if outside.any() else -np.inf
    peak = float(corr[row, col])
    if second <= 0:
        return float("inf") if peak > 0 else 0.0
    return peak / second


def _masked_normed_correlation(search: np.ndarray, search_known: np.ndarray, template: np.ndarray,
                               template_known: np.ndarray) -> np.ndarray | None:
    """Normalised cross-correlation (``TM_CCOEFF_NORMED``) over the voxels both windows know.

    ``*_known`` are 1 inside the volume and 0 where a window was padded: at
    each shift, means, variances and covariance are taken over the template
    voxels that lie inside the volume at both instants (masked NCC, Padfield
    2012), so that a beamlet cut by the volume's edge is not pulled inwards.
    Shifts overlapping less than ``MIN_OVERLAP`` of the template, or where
    either side's variance there is below ``EMPTY_WINDOW`` of the template's,
    score 0: too little to match. None when the template is uniform.
    """
    template_var = float(template[template_known > 0].var()) if template_known.any() else 0.0
    if template_var == 0 or not search.any():
        return None

    def ccorr(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
        return cv2.matchTemplate(image, kernel, cv2.TM_CCORR).astype(np.float64)

    n = np.maximum(ccorr(search_known, template_known), 1.0)
    sum_t, sum_i = ccorr(search_known, template), ccorr(search, template_known)
    var_t = ccorr(search_known, template * template) - sum_t**2 / n
    var_i = ccorr(search * search, template_known) - sum_i**2 / n
    covariance = ccorr(search, template) - sum_t * sum_i / n
    filled = ((n >= MIN_OVERLAP * template_known.sum()) & (var_t >= EMPTY_WINDOW * template_var * n)
              & (var_i >= EMPTY_WINDOW * template_var * n))
    return np.where(filled, covariance / np.sqrt(np.where(filled, var_t * var_i, 1.0)), 0.0)


def _zero_padded(image: np.ndarray, top: int, left: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The (height, width) window of ``image`` at (top, left), zero where it leaves the image, and a
    mask that is 1 inside the image (both float32)."""
    out = np.zeros((height, width), dtype=np.float32)
    known = np.zeros((height, width), dtype=np.float32)
    r0, c0 = max(top, 0), max(left, 0)
    r1, c1 = min(top + height, image.shape[0]), min(left + width, image.shape[1])
    if r1 > r0 and c1 > c0:
        out[r0 - top : r1 - top, c0 - left : c1 - left] = image[r0:r1, c0:c1]
        known[r0 - top : r1 - top, c0 - left : c1 - left] = 1.0
    return out, known


@dataclass(frozen=True)
class Match:
    """One correlation result: displacement in voxels (dx, dy), peak, ratio and border flag."""

    dx_vox: float
    dy_vox: float
    peak: float
    peak_ratio: float
    on_border: bool


def match_window(source: np.ndarray, target: np.ndarray, centre: tuple[int, int], window: int,
                 search_radius: int, offset: tuple[int, int] = (0, 0),
                 exclusion: tuple[float, float] = (2.0, 2.0)) -> Match:
    """Displacement (voxels) of the ``source`` window at ``centre`` (row, col) found in ``target``.

    Both arrays are 2-D slices of the same shape. The square window is
    ``window`` voxels wide, from ``centre − window // 2``; displacements within
    ``search_radius`` voxels of ``offset`` (rows, cols) are searched. Where the
    windows leave the slice they are padded and the padding is left out of the
    correlation (masked NCC). ``exclusion``: radii (rows, cols) in voxels of
    the peak's neighbourhood left out of the peak ratio.
    """
    top, left = centre[0] - window // 2, centre[1] - window // 2
    template, template_known = _zero_padded(source, top, left, window, window)
    search, search_known = _zero_padded(target, top + offset[0] - search_radius, left + offset[1] - search_radius,
                                        window + 2 * search_radius, window + 2 * search_radius)
    corr = _masked_normed_correlation(search, search_known, template, template_known)
    if corr is None:
        return Match(np.nan, np.nan, np.nan, 0.0, False)
    row, col, dy, dx, on_border = _peak(corr)
    return Match(dx - search_radius + offset[1], dy - search_radius + offset[0], float(corr[row, col]),
                 _peak_ratio(corr, row, col, exclusion), on_border)


def _binned(volume: np.ndarray, bins: tuple[int, int]) -> np.ndarray:
    """Block means of ``bins`` (rows, cols) voxels per slice, zero padded up to a whole block."""
    nz, ny, nx = volume.shape
    by, bx = bins
    padded = np.zeros((nz, -(-ny // by) * by, -(-nx // bx) * bx), dtype=np.float32)
    padded[:, :ny, :nx] = volume
    return padded.reshape(nz, padded.shape[1] // by, by, padded.shape[2] // bx, bx).mean(axis=(2, 4))


def coarse_displacements(volume_t0: np.ndarray, volume_t1: np.ndarray, bins: tuple[int, int],
                         neighbourhood: np.ndarray | None = None) -> np.ndarray:
    """Slice-wide displacement (dy, dx) per z-slice in voxels, (nz, 2); NaN where a slice is empty.

    Each t₀ slice, binned by ``bins`` (rows, cols) voxels, less its median
    (the background) and kept only where ``neighbourhood`` (ny, nx) is True,
    is cross-correlated with the zero-padded binned t₁ slice at every shift
    that overlaps. The correlation is normalised by the energy of the whole
    slices, not of the overlap, so that the shift bringing the most beamlets
    into register wins.
    """
    source, target = (np.clip(v - np.median(v, axis=(1, 2), keepdims=True), 0, None).astype(np.float32)
                      for v in (_binned(volume_t0, bins), _binned(volume_t1, bins)))
    if neighbourhood is not None:
        source *= _binned(neighbourhood[None].astype(np.float32), bins)[0] > 0
    _, ny, nx = source.shape
    out = np.full((source.shape[0], 2), np.nan)
    for k in range(source.shape[0]):
        norm = float(np.sqrt(np.sum(source[k].astype(np.float64) ** 2) * np.sum(target[k].astype(np.float64) ** 2)))
        if norm == 0:
            continue
        padded = np.pad(target[k], ((ny - 1, ny - 1), (nx - 1, nx - 1)))
        _, _, dy, dx, _ = _peak(cv2.matchTemplate(padded, source[k], cv2.TM_CCORR) / norm)
        out[k] = ((dy - (ny - 1)) * bins[0], (dx - (nx - 1)) * bins[1])
    return out


def _without_jumps(coarse: np.ndarray, half: int, jump: float) -> np.ndarray:
    """``coarse`` (nz, 2) voxels with each slice further than ``jump`` voxels from the median of the
    ±``half`` slices around it (NaN ignored) replaced by that median: a jump to another beamlet's place."""
    if half < 1 or not np.isfinite(jump) or not np.isfinite(coarse).any():
        return coarse
    padded = np.pad(coarse, ((half, half), (0, 0)), constant_values=np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN neighbourhood stays NaN
        median = np.nanmedian(np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1, axis=0), axis=-1)
    jumped = np.hypot(*(coarse - median).T) > jump
    return np.where(jumped[:, None], median, coarse)


def _axes_um(beamlets: Sequence[Beamlet], z_um: np.ndarray) -> np.ndarray:
    """(beamlets, slices, 2): the (x, y) of each beamlet's axis in every slice (tilted beamlets move)."""
    return np.stack([np.stack(np.broadcast_arrays(*b.centre_um(z_um)), axis=-1) for b in beamlets])


def _spacing_um(axes_um: np.ndarray) -> np.ndarray:
    """Lateral distance from each beamlet to its nearest neighbour, µm, the median over the slices (a
    crossing, where two axes meet in a few slices, does not shrink every window; inf for a lone beamlet)."""
    offsets = axes_um[:, None] - axes_um[None, :]
    distance = np.hypot(offsets[..., 0], offsets[..., 1])  # (b, b, slices)
    distance[np.arange(len(axes_um)), np.arange(len(axes_um))] = np.inf
    return np.median(distance.min(axis=1), axis=1)


def _has_beamlet(truth_t0: np.ndarray, grid: EvalGrid, axis_um: np.ndarray, fwhm_um: float) -> np.ndarray:
    """Per z-slice: truth within half a FWHM of the beamlet's axis (``axis_um`` (slices, 2)) above
    ``PRESENCE_LEVEL`` of its maximum."""
    x, y = grid.axis_um("x"), grid.axis_um("y")
    radius = max(fwhm_um / 2, 0.5 * float(np.hypot(*grid.spacing_um[:2])))
    level = PRESENCE_LEVEL * float(truth_t0.max())
    present = np.zeros(len(axis_um), dtype=bool)
    for k, (cx, cy) in enumerate(axis_um):
        near = np.hypot(x[None, :] - cx, y[:, None] - cy) <= radius
        present[k] = bool(near.any()) and truth_t0[k][near].max() > level
    return present


def beamlet_displacements(
    volume_t0: np.ndarray,
    volume_t1: np.ndarray,
    grid: EvalGrid,
    beamlets: Sequence[Beamlet],
    dt_s: float,
    settings: CorrelationSettings = CorrelationSettings(),
    true_displacement_um: Callable[[np.ndarray], np.ndarray] | None = None,
    truth_t0: np.ndarray | None = None,
    truth_t1: np.ndarray | None = None,
) -> pd.DataFrame:
    """Per beamlet and z-slice: measured displacement (µm), velocity (µm/s), SNR and flags.

    ``true_displacement_um(points (N, 3) µm) -> (N, 3) µm`` gives the advected
    beamlet centre line; its columns ``true_*`` are added when it is given.
    ``truth_t0``, the ground truth at t₀ on ``grid``, sets ``has_beamlet``:
    whether the beamlet crosses the slice (True everywhere without it); with
    ``truth_t1`` and the true displacement, the moved beamlet must cross it at
    t₁ too (a flow with w ≠ 0 carries beamlets out of the top slices).
    ``coarse_dx_um``/``coarse_dy_um`` are the slice-wide first-pass estimate.
    """
    for name, volume in (("volume_t0", volume_t0), ("volume_t1", volume_t1), ("truth_t0", truth_t0)):
        if volume is not None and volume.shape != grid.shape:
            raise ParameterError(f"{name} has shape {volume.shape}, not the grid's {grid.shape}")
    if dt_s <= 0:
        raise ParameterError(f"velocity needs two instants with Δt > 0, got Δt = {dt_s} s")
    if not beamlets:
        raise ParameterError("velocity needs at least one beamlet")
    pitch_x, pitch_y, pitch_z = grid.spacing_um
    x_axis, y_axis, z_axis = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    source = np.ascontiguousarray(volume_t0, dtype=np.float32)
    target = np.ascontiguousarray(volume_t1, dtype=np.float32)
    axes = _axes_um(beamlets, z_axis)
    spacing = _spacing_um(axes)
    fwhm = np.array([b.fwhm_um for b in beamlets])
    window_um = np.minimum(settings.window_um, spacing - fwhm)
    radius_um = np.minimum(settings.search_radius_fwhm * fwhm, (spacing - fwhm) / 2)
    neighbourhood = np.zeros(grid.shape[1:], dtype=bool)
    for axis_um, width in zip(axes, window_um):
        (x_lo, y_lo), (x_hi, y_hi) = axis_um.min(axis=0), axis_um.max(axis=0)
        neighbourhood |= ((x_axis >= x_lo - width / 2) & (x_axis <= x_hi + width / 2))[None, :] & \
            ((y_axis >= y_lo - width / 2) & (y_axis <= y_hi + width / 2))[:, None]
    pitch = min(pitch_x, pitch_y)
    coarse_um = settings.coarse_pitch_fwhm * float(fwhm.mean())
    bins = (max(int(round(coarse_um / pitch_y)), 1), max(int(round(coarse_um / pitch_x)), 1))
    coarse = coarse_displacements(source, target, bins, neighbourhood)
    coarse = _without_jumps(coarse, int(round(fwhm.mean() / pitch_z)), spacing.min() / 2 / pitch)
    offsets = np.where(np.isfinite(coarse), np.round(coarse), 0).astype(int)
    rows = []
    for b_index, beamlet in enumerate(beamlets):
        window = max(int(round(window_um[b_index] / pitch)), 3)
        radius = max(int(np.ceil(radius_um[b_index] / pitch)), 2)
        exclusion = (settings.peak_exclusion_fwhm * beamlet.fwhm_um / pitch_y,
                     settings.peak_exclusion_fwhm * beamlet.fwhm_um / pitch_x)
        present = (_has_beamlet(truth_t0, grid, axes[b_index], beamlet.fwhm_um) if truth_t0 is not None
                   else np.ones(len(z_axis), dtype=bool))
        for k, z in enumerate(z_axis):
            x0, y0 = axes[b_index, k]
            centre = (int(np.argmin(np.abs(y_axis - y0))), int(np.argmin(np.abs(x_axis - x0))))
            m = match_window(source[k], target[k], centre, window, radius, tuple(offsets[k]), exclusion)
            valid = (np.isfinite(m.dx_vox) and not m.on_border and m.peak >= settings.min_peak
                     and m.peak_ratio >= settings.min_peak_ratio)
            rows.append({
                "beamlet": b_index, "x0_um": x0, "y0_um": y0, "z_um": z,
                "dx_um": m.dx_vox * pitch_x, "dy_um": m.dy_vox * pitch_y,
                "u_um_s": m.dx_vox * pitch_x / dt_s, "v_um_s": m.dy_vox * pitch_y / dt_s,
                "coarse_dx_um": coarse[k, 1] * pitch_x, "coarse_dy_um": coarse[k, 0] * pitch_y,
                "peak": m.peak, "peak_ratio": m.peak_ratio, "on_border": m.on_border, "valid": bool(valid),
                "has_beamlet": bool(present[k]),
            })
    table = pd.DataFrame(rows)
    if true_displacement_um is not None:
        points = table[["x0_um", "y0_um", "z_um"]].to_numpy(dtype=np.float64)
        truth = np.asarray(true_displacement_um(points))
        table["true_dx_um"], table["true_dy_um"] = truth[:, 0], truth[:, 1]
        table["true_u_um_s"], table["true_v_um_s"] = truth[:, 0] / dt_s, truth[:, 1] / dt_s
        if truth_t1 is not None:  # the moved beamlet must also cross the slice at t₁ (w ≠ 0 empties slices)
            moved = axes + truth[:, :2].reshape(axes.shape)
            table["has_beamlet"] &= np.concatenate([
                _has_beamlet(truth_t1, grid, moved[b], beamlets[b].fwhm_um) for b in range(len(beamlets))])
    return table
