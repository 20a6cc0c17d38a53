"""Synthetic FIMic images by Monte Carlo point splatting, and analytic ground truth.

Rendering (thesis §3.2.1, Appendix 1): points are drawn from each beamlet's
intensity E₀ in batches, carried by the flow to the instant, projected into
every used view (thesis Eq. 2.1), rounded to the nearest pixel and
scatter-added into the full-sensor image and the per-view elemental-image
(EI) stack in the same pass; points off the sensor (or off their EI) are
dropped. Each point of beamlet b carries V_b/(N·s²), V_b = ∫E₀ dV and s the
object-space pixel, so a pixel holds the line integral ∫E dz (µm) through
its footprint, whatever the number of points N. Sampling stops when the
normalised RMS change between successive peak-normalised sensor images,
√mean((Î_k − Î_{k−1})²) over all sensor pixels, falls below a tolerance
(0.5 %, thesis), or at a maximum number of points.

Ground truth (docs/architecture.md §3): E₁(X) = E₀(Φ⁻¹(X)), the t = 0 intensity at the
backward-advected voxel centres.
"""

from __future__ import annotations

import math
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
from numba import njit
from scipy.ndimage import gaussian_filter

from bench.core.progress import progress_bar
from bench.simulation.beamlets import BeamletArray, anchor_um, ends_um, normals
from bench.simulation.camera import Camera
from bench.core.errors import ParameterError
from bench.core.memory import check_grid_memory
from bench.simulation.flows import Flow, advect
from bench.core.geometry import FIMicGeometry
from bench.simulation.presets import apply_preset
from bench.core.problem import EvalGrid
from bench.core.resources import compute_threads


@dataclass(frozen=True)
class SynthesisParams:
    """Parameters every synthetic dataset shares (defaults: thesis Table 3.2, Appendix 1).

    Dataset plug-ins extend this with their flow parameters and instants.
    The beamlet grid is centred at (``beamlet_centre_x_um``, ``_y_um``) and
    its axes cross the depth ``beamlet_centre_z_um`` there; lengths are
    along the axes (see :meth:`bench.simulation.beamlets.BeamletArray.grid`).
    """

    seed: int = 0
    batch_points: int = 10_000  # per beamlet and batch (thesis §3.2.1)
    tolerance: float = 0.005  # normalised RMS change that stops sampling (thesis: 0.5 %)
    max_points: int = 400_000  # per beamlet
    beamlet_columns: int = 3  # along x (Table 3.2: 3 × 2)
    beamlet_rows: int = 2  # along y
    beamlet_spacing_um: float = 500.0  # Table 3.2
    beamlet_fwhm_um: float = 90.0  # Table 3.2
    beamlet_length_um: float = 1800.0  # along the axis (Table 3.2: the depth of the volume)
    beamlet_tilt_deg: float = 0.0  # axes to the optical axis z (thesis: 0, along z)
    beamlet_azimuth_deg: float = 0.0  # direction of the tilt, from +x towards +y
    beamlet_centre_x_um: float = 0.0
    beamlet_centre_y_um: float = 0.0
    beamlet_centre_z_um: float = 0.0
    beamlet_layout: str = "parallel"  # or "crossing": a second family turned by crossing_angle_deg
    crossing_angle_deg: float = 30.0  # between the two families of the crossing layout
    crossing_shift_um: float = 0.0  # of the second family's grid along the azimuth (0: they cross at the anchors)
    grid: int = 256  # ground-truth voxels per axis (thesis §3.2.3)
    map_stride: int = 16  # coarsest voxel stride of the exact inverse flow map in x, y (refined where needed)
    # --- imaging (docs/imaging.md): None takes the value of ``preset`` (bench/simulation/presets.py) ---
    preset: str = "ideal"  # ideal, thesis, lab or low_light (docs/imaging.md)
    renderer: str | None = None  # "exact" (deterministic quadrature) or "montecarlo" (the thesis' splatting)
    contrast: str | None = None  # "bright" tags, or "bleached": dark tags on the dye's fluorescence
    camera: bool | None = None  # counts with shot and read noise (False: noise-free, scaled to 16 bits)
    photons_peak: float | None = None  # photons per px at the brightest tag pixel (bleached: of the dye)
    background_fraction: float | None = None  # uniform stray light, in units of photons_peak
    blur_sigma_px: float | None = None  # Gaussian smoothing of the images, full-resolution px (0: off)
    bleach_depth: float = 0.5  # bleached fraction of the dye at a beamlet's peak (assumed)
    reference_frames: int = 10  # bleached: frames averaged into the untagged reference
    quantum_efficiency: float = Camera.quantum_efficiency  # e⁻ per photon (sCMOS, docs/imaging.md)
    read_noise_e: float = Camera.read_noise_e  # rms, e⁻
    dark_offset_counts: float = Camera.dark_offset_counts
    gain_counts_per_e: float = Camera.gain_counts_per_e
    bit_depth: int = Camera.bit_depth
    full_well_e: float = Camera.full_well_e
    optics: str | None = None  # "fimic": depth-dependent Gaussian PSF of Table 2.1 (bench/core/optics.py), or "none"
    focus_z_um: float = 0.0  # focal plane of the views
    calibration_error_px: float | None = None  # RMS per-view offset error of the methods' calibration, px
    calibration_tilt_error: float = 0.0  # RMS per-view slope error of a_x, a_y (dimensionless)
    calibration_seed: int = 0
    diffusion_um2_s: float | None = None  # tag diffusivity: σ² grows by 2DΔt (Rhodamine 6G: 414)
    signal_ratio_t1: float = 1.0  # tag intensity at t1 over t0 (exponential in t)
    slab_um: float = 10.0  # exact renderer: slab thickness along the beamlet axis
    cross_nodes: int = 1  # exact renderer: 1, or 7-15 lattice pieces per axis of the cross-section

    def __post_init__(self) -> None:
        times = getattr(self, "times_s", None)  # declared by the plug-ins with a flow
        if times is not None:
            check_instants(tuple(times))
        _check_finite(self)
        if self.batch_points < 1 or self.max_points < self.batch_points:
            raise ParameterError(f"need 1 ≤ batch_points ≤ max_points (got {self.batch_points}, {self.max_points})")
        if not 0 < self.tolerance < 1:
            raise ParameterError(f"tolerance must lie in (0, 1), not {self.tolerance}")
        if self.grid < 4 or self.map_stride < 1:
            raise ParameterError("need grid ≥ 4 and map_stride ≥ 1")
        check_grid_memory(self.grid, len(times) if times is not None else 1, "grid")
        apply_preset(self)
        beamlets = self.beamlet_array()
        _check_inside(beamlets, self.eval_grid().bounds_um, self.beamlet_length_um)
        if self.beamlet_layout == "crossing" and not len(self.crossings_um()):
            raise ParameterError(
                f"the crossing layout's families never meet inside the volume (angle {self.crossing_angle_deg}°, "
                f"shift {self.crossing_shift_um} µm); set crossing_shift_um = 0 or raise crossing_angle_deg")

    def beamlet_array(self) -> BeamletArray:
        return BeamletArray.grid(columns=self.beamlet_columns, rows=self.beamlet_rows,
                                 spacing_um=self.beamlet_spacing_um, fwhm_um=self.beamlet_fwhm_um,
                                 length_um=self.beamlet_length_um, tilt_deg=self.beamlet_tilt_deg,
                                 azimuth_deg=self.beamlet_azimuth_deg,
                                 centre_um=(self.beamlet_centre_x_um, self.beamlet_centre_y_um,
                                            self.beamlet_centre_z_um),
                                 layout=self.beamlet_layout, crossing_angle_deg=self.crossing_angle_deg,
                                 crossing_shift_um=self.crossing_shift_um)

    def eval_grid(self) -> EvalGrid:
        return EvalGrid((self.grid,) * 3)

    def crossings_um(self) -> np.ndarray:
        """Crossings (n, 3) µm of beamlet axes at t = 0 inside the volume (empty for a parallel layout)."""
        points = self.beamlet_array().crossings_um()
        (x0, x1), (y0, y1), (z0, z1) = self.eval_grid().bounds_um
        inside = np.all((points >= (x0, y0, z0)) & (points <= (x1, y1, z1)), axis=1)
        return points[inside]


def _check_inside(beamlets: BeamletArray, bounds_um: tuple[tuple[float, float], ...], length_um: float) -> None:
    """Raise :class:`ParameterError` when an anchor or an end of a beamlet's axis lies outside the box."""
    low, high = np.array([b[0] for b in bounds_um]), np.array([b[1] for b in bounds_um])
    box = [list(b) for b in bounds_um]
    for i, b in enumerate(beamlets.beamlets):
        anchor = anchor_um(b)
        if np.any(anchor < low) or np.any(anchor > high):
            raise ParameterError(f"beamlet {i} is centred at {np.round(anchor, 1).tolist()} µm, outside the volume "
                                 f"{box}; move it with beamlet_centre_x_um, _y_um, _z_um")
    for i, b in enumerate(beamlets.beamlets):
        ends = ends_um(b)
        outside = np.any((ends < low - 1e-6) | (ends > high + 1e-6), axis=1)
        if outside.any():
            raise ParameterError(
                f"beamlet {i} ends at {np.round(ends[outside][0], 1).tolist()} µm, outside the volume {box}; "
                f"give beamlet_length_um ≤ {math.floor(_longest(beamlets, low, high))} (now {length_um:g}) "
                f"or lower the tilt")


def _longest(beamlets: BeamletArray, low: np.ndarray, high: np.ndarray) -> float:
    """The longest axis length (µm) that keeps both ends of every beamlet inside [low, high]."""
    longest = np.inf
    for b in beamlets.beamlets:
        anchor, d = anchor_um(b), np.abs(b.direction)
        room = np.minimum(anchor - low, high - anchor)
        longest = min(longest, float(np.min(2.0 * room[d > 0] / d[d > 0])))
    return longest


@dataclass
class Rendering:
    """Images of one instant: line integrals ∫E dz in µm (float64).

    ``sensor`` is the full sensor (H, W); ``views`` the EI stack (n_views, n, n)
    in ``geometry.view_numbers`` order. ``history`` lists (points per beamlet,
    normalised RMS change) after every batch from the second on (Monte Carlo;
    the exact renderer, :mod:`bench.simulation.render_exact`, has none and 0 points).
    """

    sensor: np.ndarray
    views: np.ndarray
    points_per_beamlet: int
    converged: bool
    history: list[tuple[int, float]] = field(default_factory=list)
    seconds: float = 0.0


def splat(points_um: np.ndarray, weights: np.ndarray | float, geometry: FIMicGeometry, sensor: np.ndarray,
          views: np.ndarray) -> None:
    """Scatter-add the points' ``weights`` into ``sensor`` (H, W) and the EI stack ``views`` in place.

    Each point goes to the nearest pixel (pixel i covers [i − ½, i + ½)) of
    every used view; points off the sensor, or off their view's EI, are dropped.
    """
    h, w = geometry.sensor_shape
    n = geometry.ei_size_px
    weights = np.broadcast_to(np.asarray(weights, dtype=np.float64), (len(points_um),))
    sensor_index, sensor_weight, ei_index, ei_weight = [], [], [], []
    for i, view in enumerate(geometry.used_views):
        u, v = geometry.project(points_um, view)
        iu, iv = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
        on = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        sensor_index.append(iv[on] * w + iu[on])
        sensor_weight.append(weights[on])
        eu, ev = geometry.project_ei(points_um, view)
        eu, ev = np.floor(eu + 0.5).astype(np.int64), np.floor(ev + 0.5).astype(np.int64)
        on = (eu >= 0) & (eu < n) & (ev >= 0) & (ev < n)
        ei_index.append((i * n + ev[on]) * n + eu[on])
        ei_weight.append(weights[on])
    sensor += np.bincount(np.concatenate(sensor_index), np.concatenate(sensor_weight),
                          minlength=h * w).reshape(h, w)
    views += np.bincount(np.concatenate(ei_index), np.concatenate(ei_weight), minlength=views.size).reshape(views.shape)


def rms_change(image: np.ndarray, previous: np.ndarray) -> float:
    """√mean((I/max I − J/max J)²): the normalised RMS change between two images."""
    a, b = image.max(), previous.max()
    if a <= 0 or b <= 0:
        return float("inf")
    return float(np.sqrt(np.mean((image / a - previous / b) ** 2)))


def render_instant(
    beamlets: BeamletArray,
    geometry: FIMicGeometry,
    *,
    params: SynthesisParams,
    transport: Callable[[np.ndarray], np.ndarray] | None = None,
    progress: bool = False,
    label: str = "render",
) -> Rendering:
    """Monte Carlo images of the beamlets carried to one instant by ``transport``.

    ``transport`` maps t = 0 positions (N, 3) µm to the instant's (None: t = 0).
    The generator is seeded with ``params.seed`` on every call, so all
    instants image the same particles, and the same inputs give the same bytes.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    sensor = np.zeros(geometry.sensor_shape)
    n = geometry.ei_size_px
    views = np.zeros((len(geometry.used_views), n, n))
    pixel_area = geometry.um_per_px**2
    point_weights = np.repeat([beamlets.volume_um3(b) / pixel_area for b in beamlets.beamlets], params.batch_points)
    history: list[tuple[int, float]] = []
    previous: np.ndarray | None = None
    points = 0
    converged = False
    max_batches = params.max_points // params.batch_points
    with progress_bar(total=max_batches, desc=label, unit="batch", enabled=progress, leave=False) as bar:
        while points + params.batch_points <= params.max_points:
            moved = np.concatenate([beamlets.sample(b, params.batch_points, rng) for b in beamlets.beamlets])
            if transport is not None:
                moved = transport(moved)
            splat(moved, point_weights, geometry, sensor, views)
            points += params.batch_points
            bar.update()
            if previous is not None:
                change = rms_change(sensor, previous)
                history.append((points, change))
                bar.set_postfix_str(f"change {100 * change:.3f} %")
                if change < params.tolerance:
                    converged = True
                    break
            previous = sensor.copy()
    sensor /= points
    views /= points
    if params.blur_sigma_px > 0:
        sensor = gaussian_filter(sensor, params.blur_sigma_px)
        views = gaussian_filter(views, (0, params.blur_sigma_px, params.blur_sigma_px))
    return Rendering(sensor, views, points, converged, history, time.perf_counter() - start)


# The inverse flow map is computed exactly on a lattice and interpolated in between. Each slab takes the
# coarsest stride of MAP_STRIDES (up to map_stride) whose interpolated map, tried on the slab's middle
# level, is within MAP_TOLERANCE_UM of the exact one at the middle of every other cell near a beamlet
# (E₀ > 1 % there, ends aside): 0.2 µm moves a 90 µm beamlet's truth by at most 0.3 % of its peak (its
# steepest slope is 0.61/σ). Where an end face of a beamlet sweeps through a voxel, a map error this small
# can still flip that voxel between inside and outside.
MAP_TOLERANCE_UM = 0.2
MAP_STRIDES = (32, 16, 8, 5, 3, 2, 1)


def _lattice(n: int, stride: int) -> np.ndarray:
    """Indices 0, stride, 2·stride, … plus the last one n − 1."""
    return np.unique(np.append(np.arange(0, n, stride), n - 1))


def _cubic_taps(n: int, lattice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 lattice nodes (n, 4) around each index 0 … n − 1 and their cubic Lagrange weights (n, 4).

    Local cubic interpolation is exact for cubic polynomials, so for
    Poiseuille's parabola and the stagnation flow's map, linear in x and y.
    """
    interval = np.clip(np.searchsorted(lattice, np.arange(n), side="right") - 1, 0, len(lattice) - 2)
    taps = np.clip(interval - 1, 0, len(lattice) - 4)[:, None] + np.arange(4)
    nodes = lattice[taps].astype(np.float64)
    at = np.arange(n, dtype=np.float64)[:, None]
    weights = np.ones((n, 4))
    for t in range(4):
        for s in range(4):
            if s != t:
                weights[:, t] *= (at[:, 0] - nodes[:, s]) / (nodes[:, t] - nodes[:, s])
    return taps, weights


@njit(cache=True, nogil=True)
def _upsample(coarse: np.ndarray, taps_y: np.ndarray, weights_y: np.ndarray, taps_x: np.ndarray,
              weights_x: np.ndarray, out: np.ndarray) -> None:
    """out[..., j, i] = Σ wy[j, s] wx[i, t] coarse[..., taps_y[j, s], taps_x[i, t]] (arrays (z, 3, y, x))."""
    for k in range(coarse.shape[0]):
        for c in range(coarse.shape[1]):
            rows = np.zeros((taps_y.shape[0], coarse.shape[3]))
            for j in range(taps_y.shape[0]):
                for s in range(4):
                    rows[j] += weights_y[j, s] * coarse[k, c, taps_y[j, s]]
            for j in range(taps_y.shape[0]):
                for i in range(taps_x.shape[0]):
                    value = 0.0
                    for t in range(4):
                        value += weights_x[i, t] * rows[j, taps_x[i, t]]
                    out[k, c, j, i] = value


def ground_truth(
    beamlets: BeamletArray,
    grid: EvalGrid,
    *,
    flow: Flow | None = None,
    t_s: float = 0.0,
    max_step_s: float = np.inf,
    stride: int = 1,
    slab: int = 8,
    progress: bool = False,
) -> np.ndarray:
    """E₁ = E₀(Φ⁻¹(X)) at the voxel centres of ``grid``: float32 (nz, ny, nx).

    Φ⁻¹ is backward RK4 advection from ``t_s`` to 0. With ``stride`` > 1 it is
    computed exactly on every ``stride``-th voxel in x and y of each z-level
    (and the last one) and the displacement in between is interpolated by
    local cubics (:func:`_cubic_taps`); where that misses the exact map by
    more than MAP_TOLERANCE_UM at check voxels near a beamlet, the slab's
    lattice is finer. z is never subsampled (the mean shear of a channel and the
    stagnation flow's boundary layer vary along it). Slabs of ``slab``
    z-levels run on :func:`bench.core.resources.compute_threads` threads.
    """
    nz, ny, nx = grid.shape
    x, y, z = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    out = np.empty(grid.shape, dtype=np.float32)
    moving = flow is not None and t_s != 0.0
    xs, ys = x.astype(np.float32)[None, None, :], y.astype(np.float32)[None, :, None]
    ix_all, iy_all = np.arange(nx), np.arange(ny)
    # Strides from ``stride`` down to 1 (the last), each leaving ≥ 4 lattice points per axis for the cubics.
    strides = [s for s in (stride, *MAP_STRIDES) if s <= stride and (s == 1 or min(nx, ny) > 3 * s)] if moving else []
    lattices = [_Lattice(nx, ny, s) for s in dict.fromkeys(strides)]

    def exact_shift(zs: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        """Φ⁻¹(X) − X (z, 3, y, x) at the voxels zs × y[iy] × x[ix]."""
        zz, yy, xx = np.meshgrid(zs, y[iy], x[ix], indexing="ij")
        points = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
        moved = advect(flow, points, t_s, 0.0, max_step_s=max_step_s)
        return np.moveaxis((moved - points).reshape(len(zs), len(iy), len(ix), 3), -1, 1)

    def truth(zs: np.ndarray, iy: np.ndarray, ix: np.ndarray, shift: np.ndarray, *, ends: bool = True) -> np.ndarray:
        """E₀(X + shift) at the voxels zs × y[iy] × x[ix], shift (z, 3, y, x)."""
        shift = shift.astype(np.float32)
        return beamlets.intensity_xyz(xs[:, :, ix] + shift[:, 0], ys[:, iy] + shift[:, 1],
                                      zs.astype(np.float32)[:, None, None] + shift[:, 2], ends=ends)

    def coarsest(k0: int) -> _Lattice:
        """The coarsest lattice whose truth at the slab's middle level is within tolerance (else stride 1)."""
        middle = min(k0 + slab // 2, nz - 1)
        level = z[middle : middle + 1]
        for lattice in lattices[:-1]:
            cy, cx = lattice.check_y, lattice.check_x
            interpolated = lattice.interpolate(exact_shift(level, lattice.iy, lattice.ix))[:, :, cy][:, :, :, cx]
            exact = exact_shift(level, cy, cx)
            near = truth(level, cy, cx, exact, ends=False) > 0.01
            if not near.any() or np.abs(interpolated - exact).max(axis=1)[near].max() <= MAP_TOLERANCE_UM:
                return lattice
        return lattices[-1]

    def fill(k0: int) -> None:
        zs = z[k0 : k0 + slab]
        if not moving:
            out[k0 : k0 + slab] = beamlets.intensity_xyz(xs, ys, zs.astype(np.float32)[:, None, None])
            return
        lattice = coarsest(k0)
        out[k0 : k0 + slab] = truth(zs, iy_all, ix_all, lattice.interpolate(exact_shift(zs, lattice.iy, lattice.ix)))

    starts, threads = range(0, nz, slab), compute_threads()
    with ThreadPoolExecutor(threads) as pool:
        done = pool.map(fill, starts) if threads > 1 else map(fill, starts)
        with progress_bar(total=len(starts), desc="ground truth", unit="slab", enabled=progress, leave=False) as bar:
            for _ in done:
                bar.update()
    return out


class _Lattice:
    """Every ``stride``-th voxel in x and y (and the last), its interpolation to all voxels, check voxels."""

    def __init__(self, nx: int, ny: int, stride: int) -> None:
        self.stride = stride
        self.ix, self.iy = _lattice(nx, stride), _lattice(ny, stride)
        if stride > 1:
            self.taps_x, self.taps_y = _cubic_taps(nx, self.ix), _cubic_taps(ny, self.iy)
        # The middles of every other cell, where the interpolation is furthest from its data.
        self.check_x = ((self.ix[:-1] + self.ix[1:]) // 2)[::2]
        self.check_y = ((self.iy[:-1] + self.iy[1:]) // 2)[::2]

    def interpolate(self, shift: np.ndarray) -> np.ndarray:
        """The lattice's values (z, 3, y, x) on every voxel (z, 3, ny, nx)."""
        if self.stride == 1:
            return shift
        out = np.empty(shift.shape[:2] + (len(self.taps_y[0]), len(self.taps_x[0])))
        _upsample(np.ascontiguousarray(shift), *self.taps_y, *self.taps_x, out)
        return out


def convergence_table(histories: list[list[tuple[int, float]]]) -> pd.DataFrame:
    """Tidy table (instant, points_per_beamlet, rms_change) of the convergence histories."""
    rows = [
        {"instant": i, "points_per_beamlet": points, "rms_change": change}
        for i, history in enumerate(histories)
        for points, change in history
    ]
    return pd.DataFrame(rows, columns=["instant", "points_per_beamlet", "rms_change"])


def plot_convergence(table: pd.DataFrame, tolerance: float, path: Path, *, times_s: list[float]) -> None:
    """PNG of the normalised RMS change vs points per beamlet (thesis Fig. A1.1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    for instant, rows in table.groupby("instant"):
        ax.semilogy(rows["points_per_beamlet"], 100 * rows["rms_change"], "o-", ms=3,
                    label=f"t{instant} = {times_s[int(instant)]:.4g} s")
    ax.axhline(100 * tolerance, color="k", ls="--", lw=1, label=f"tolerance {100 * tolerance:g} %")
    ax.set_xlabel("sample points per beamlet")
    ax.set_ylabel("normalised RMS change (%)")
    ax.set_title("Monte Carlo convergence of the sensor image")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _check_finite(params: Any) -> None:
    """A :class:`ParameterError` naming the first float field (or tuple entry) that is NaN or infinite."""
    for name in params.__dataclass_fields__:
        value = getattr(params, name)
        values = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ParameterError(f"{name} must be a finite number, not {value}")


def check_instants(times_s: tuple[float, ...]) -> None:
    """A :class:`ParameterError` unless the instants (s) are finite, start at t = 0 and increase strictly."""
    if not all(isinstance(t, (int, float)) and math.isfinite(t) for t in times_s):
        raise ParameterError(f"instants {times_s} must be finite times in s (no nan or inf)")
    if not times_s or times_s[0] != 0.0 or any(b <= a for a, b in zip(times_s, times_s[1:])):
        raise ParameterError(f"instants {times_s} must start at t = 0 s and increase strictly; "
                             f"sort them and drop repeats")


@dataclass(frozen=True)
class SyntheticCase:
    """One synthetic dataset: sampling and beamlets (``params``), the flow and the instants.

    ``times_s`` are the instants (the first is t = 0, the beamlets' tagging
    time, then strictly increasing); ``max_step_s`` bounds the RK4 step;
    ``flow_info`` is recorded in ``meta.json`` (scales, units).
    """

    params: SynthesisParams
    times_s: tuple[float, ...]
    flow: Flow | None = None
    max_step_s: float = float("inf")
    flow_info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_instants(self.times_s)
        if self.flow is None and len(self.times_s) > 1:
            raise ParameterError("instants after t = 0 need a flow")

    def transport(self, t_s: float) -> Callable[[np.ndarray], np.ndarray] | None:
        """The forward flow map from t = 0 to ``t_s`` (None at t = 0), on :func:`compute_threads` threads."""
        if t_s == 0.0:
            return None
        return lambda points: advect(self.flow, points, 0.0, t_s, max_step_s=self.max_step_s,
                                     threads=compute_threads())

    def leaving_beamlets(self, t_s: float) -> list[str]:
        """One line per beamlet whose core leaves the volume at ``t_s``.

        The core is the axis and the points half a FWHM beside it (101 points
        along the axis): it must stay inside the volume laterally, and its
        axis within half a FWHM of the z faces (a beamlet end sitting on a
        face is not resolved in depth anyway).
        """
        if t_s == 0.0:
            return []
        (x0, x1), (y0, y1), (z0, z1) = self.params.eval_grid().bounds_um
        lines = []
        beamlets = self.params.beamlet_array().beamlets
        along = np.linspace(0.0, 1.0, 101)[:, None]
        for i, b in enumerate(beamlets):
            ends = ends_um(b)
            axis = ends[0] + along * (ends[1] - ends[0])
            e1, e2 = normals(b)
            half = 0.5 * b.fwhm_um
            core = np.concatenate([axis] + [axis + sign * half * e for e in (e1, e2) for sign in (-1.0, 1.0)])
            moved = advect(self.flow, core, 0.0, t_s, max_step_s=self.max_step_s)
            lateral = (moved[:, 0] < x0) | (moved[:, 0] > x1) | (moved[:, 1] < y0) | (moved[:, 1] > y1)
            depth = (moved[: len(axis), 2] < z0 - half) | (moved[: len(axis), 2] > z1 + half)
            if lateral.any() or depth.any():
                worst = moved[np.argmax(lateral)] if lateral.any() else moved[: len(axis)][np.argmax(depth)]
                lines.append(f"beamlet {i} (at x = {b.x_um:g}, y = {b.y_um:g} µm at t = 0) leaves the volume at "
                             f"t = {t_s:g} s: its core reaches {np.round(worst, 1).tolist()} µm")
        return lines


def warn_leaving_beamlets(case: SyntheticCase, instant: int, name: str) -> None:
    """Warn once per beamlet that leaves the volume at instant ``instant`` of ``case``."""
    for line in case.leaving_beamlets(case.times_s[instant]):
        warnings.warn(f"{name} t{instant}: {line}; shorten the instants or move the beamlets "
                      f"(beamlet_centre_x_um, _y_um)", stacklevel=2)
