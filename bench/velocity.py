"""Beamlet displacement and velocity by slice-wise normalised cross-correlation (thesis §4.5).

For each beamlet and each z-slice, a square source window of the t₀ volume
centred on the beamlet is matched (OpenCV ``matchTemplate``,
``TM_CCOEFF_NORMED``) against a larger interrogation window of the t₁ volume
at the same place. The correlation peak is refined to sub-voxel precision by a
3-point Gaussian fit per axis (parabolic where the Gaussian fit is undefined);
a peak on the border of the correlation map cannot be refined and is flagged.
The signal-to-noise ratio is the peak ratio: highest correlation over the
highest one outside a ±2 voxel neighbourhood of it.

Sign convention: a displacement is the t₁ position minus the t₀ position, in
µm along +x and +y; velocity = displacement / Δt in µm/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np
import pandas as pd

from bench.errors import ParameterError
from bench.problem import Beamlet, EvalGrid


@dataclass(frozen=True)
class CorrelationSettings:
    """Window sizes in µm (64 voxels of the 256³ eval grid = 384 µm), rejection thresholds."""

    window_um: float = 384.0
    search_margin_um: float = 240.0
    min_peak_ratio: float = 1.2
    min_peak: float = 0.3

    def __post_init__(self) -> None:
        if self.window_um <= 0 or self.search_margin_um < 0:
            raise ParameterError("velocity window_um must be > 0 and search_margin_um ≥ 0")


def _subvoxel_offset(minus: float, centre: float, plus: float) -> float:
    """Peak offset in (−½, ½) from three samples: Gaussian fit, parabolic fallback."""
    if min(minus, centre, plus) > 0:
        lm, lc, lp = np.log(minus), np.log(centre), np.log(plus)
        denominator = 2.0 * (lm - 2.0 * lc + lp)
        if denominator < 0:
            return float(np.clip((lm - lp) / denominator, -0.5, 0.5))
    denominator = 2.0 * (minus - 2.0 * centre + plus)
    return float(np.clip((minus - plus) / denominator, -0.5, 0.5)) if denominator < 0 else 0.0


def _peak_ratio(corr: np.ndarray, row: int, col: int, exclusion: int = 2) -> float:
    """Highest correlation over the highest outside ±``exclusion`` voxels of it."""
    masked = corr.copy()
    masked[max(row - exclusion, 0) : row + exclusion + 1, max(col - exclusion, 0) : col + exclusion + 1] = -np.inf
    second = masked.max() if np.isfinite(masked).any() else -np.inf
    peak = corr[row, col]
    if second <= 0:
        return float("inf") if peak > 0 else 0.0
    return float(peak / second)


@dataclass(frozen=True)
class Match:
    """One correlation result: displacement in voxels (dx, dy), peak, ratio and flags."""

    dx_vox: float
    dy_vox: float
    peak: float
    peak_ratio: float
    on_border: bool
    clipped: bool


def match_window(source: np.ndarray, target: np.ndarray, centre: tuple[int, int],
                 half_window: int, margin: int) -> Match:
    """Displacement of the ``source`` window at ``centre`` (row, col) found in ``target``.

    Both arrays are 2-D slices of the same shape. Windows leaving the slice are
    clipped to it and flagged ``clipped``; the displacement stays correct.
    """
    ny, nx = source.shape
    r, c = centre
    t_lo = (max(r - half_window, 0), max(c - half_window, 0))
    t_hi = (min(r + half_window, ny), min(c + half_window, nx))
    s_lo = (max(t_lo[0] - margin, 0), max(t_lo[1] - margin, 0))
    s_hi = (min(t_hi[0] + margin, ny), min(t_hi[1] + margin, nx))
    clipped = (t_lo != (r - half_window, c - half_window) or t_hi != (r + half_window, c + half_window)
               or s_lo != (t_lo[0] - margin, t_lo[1] - margin) or s_hi != (t_hi[0] + margin, t_hi[1] + margin))
    template = np.ascontiguousarray(source[t_lo[0] : t_hi[0], t_lo[1] : t_hi[1]], dtype=np.float32)
    search = np.ascontiguousarray(target[s_lo[0] : s_hi[0], s_lo[1] : s_hi[1]], dtype=np.float32)
    nan = Match(np.nan, np.nan, np.nan, 0.0, False, clipped)
    if template.size == 0 or template.std() == 0 or search.std() == 0:
        return nan
    corr = cv2.matchTemplate(search, template, cv2.TM_CCOEFF_NORMED)
    corr = np.where(np.isfinite(corr), corr, -1.0)
    row, col = np.unravel_index(int(np.argmax(corr)), corr.shape)
    on_border = row in (0, corr.shape[0] - 1) or col in (0, corr.shape[1] - 1)
    dy = float(row)
    dx = float(col)
    if 0 < row < corr.shape[0] - 1:
        dy += _subvoxel_offset(corr[row - 1, col], corr[row, col], corr[row + 1, col])
    if 0 < col < corr.shape[1] - 1:
        dx += _subvoxel_offset(corr[row, col - 1], corr[row, col], corr[row, col + 1])
    # Zero displacement puts the template at its own place inside the search window.
    dy -= t_lo[0] - s_lo[0]
    dx -= t_lo[1] - s_lo[1]
    return Match(dx, dy, float(corr[row, col]), _peak_ratio(corr, row, col), bool(on_border), bool(clipped))


def beamlet_displacements(
    volume_t0: np.ndarray,
    volume_t1: np.ndarray,
    grid: EvalGrid,
    beamlets: Sequence[Beamlet],
    dt_s: float,
    settings: CorrelationSettings = CorrelationSettings(),
    true_displacement_um: Callable[[np.ndarray], np.ndarray] | None = None,
) -> pd.DataFrame:
    """Per beamlet and z-slice: measured displacement (µm), velocity (µm/s), SNR and flags.

    ``true_displacement_um(points (N, 3) µm) -> (N, 3) µm`` gives the advected
    beamlet centre line; its columns ``true_*`` are added when it is given.
    """
    if volume_t0.shape != grid.shape or volume_t1.shape != grid.shape:
        raise ParameterError(f"volumes {volume_t0.shape}, {volume_t1.shape} do not match the grid {grid.shape}")
    if dt_s <= 0:
        raise ParameterError(f"velocity needs two instants with Δt > 0, got Δt = {dt_s} s")
    dx_um, dy_um, _ = grid.spacing_um
    x_axis, y_axis, z_axis = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    half = max(int(round(settings.window_um / dx_um / 2)), 2)
    margin = int(np.ceil(settings.search_margin_um / dx_um))
    rows = []
    for b_index, beamlet in enumerate(beamlets):
        col = int(np.argmin(np.abs(x_axis - beamlet.x_um)))
        row = int(np.argmin(np.abs(y_axis - beamlet.y_um)))
        for k, z in enumerate(z_axis):
            m = match_window(volume_t0[k], volume_t1[k], (row, col), half, margin)
            valid = (np.isfinite(m.dx_vox) and not m.on_border and m.peak >= settings.min_peak
                     and m.peak_ratio >= settings.min_peak_ratio)
            rows.append({
                "beamlet": b_index, "x0_um": beamlet.x_um, "y0_um": beamlet.y_um, "z_um": z,
                "dx_um": m.dx_vox * dx_um, "dy_um": m.dy_vox * dy_um,
                "u_um_s": m.dx_vox * dx_um / dt_s, "v_um_s": m.dy_vox * dy_um / dt_s,
                "peak": m.peak, "peak_ratio": m.peak_ratio, "on_border": m.on_border,
                "clipped": m.clipped, "valid": bool(valid),
            })
    table = pd.DataFrame(rows)
    if true_displacement_um is not None and len(table):
        points = table[["x0_um", "y0_um", "z_um"]].to_numpy(dtype=np.float64)
        truth = np.asarray(true_displacement_um(points))
        table["true_dx_um"], table["true_dy_um"] = truth[:, 0], truth[:, 1]
        table["true_u_um_s"], table["true_v_um_s"] = truth[:, 0] / dt_s, truth[:, 1] / dt_s
    return table


def velocity_errors(table: pd.DataFrame) -> dict[str, float]:
    """RMS error and bias of the streamwise velocity, % of the maximum true |u|; rejected fraction."""
    if "true_u_um_s" not in table:
        raise ParameterError("velocity errors need the true displacement (true_displacement_um)")
    u_max = float(np.nanmax(np.abs(table["true_u_um_s"]))) if len(table) else 0.0
    valid = table[table["valid"]]
    rejected = 1.0 - len(valid) / len(table) if len(table) else 1.0
    if not len(valid) or u_max == 0:
        return {"velocity_rms_pct": float("nan"), "velocity_bias_pct": float("nan"),
                "velocity_rejected_frac": rejected}
    error = valid["u_um_s"] - valid["true_u_um_s"]
    error_v = valid["v_um_s"] - valid["true_v_um_s"]
    return {
        "velocity_rms_pct": float(100 * np.sqrt(np.mean(error**2)) / u_max),
        "velocity_bias_pct": float(100 * np.mean(error) / u_max),
        "velocity_v_rms_pct": float(100 * np.sqrt(np.mean(error_v**2)) / u_max),
        "velocity_rejected_frac": float(rejected),
    }
