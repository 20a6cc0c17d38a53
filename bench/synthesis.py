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

Ground truth (DESIGN.md §3): E₁(X) = E₀(Φ⁻¹(X)), the t = 0 intensity at the
backward-advected voxel centres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from scipy.interpolate import RectBivariateSpline
from scipy.ndimage import gaussian_filter
from tqdm import tqdm

from bench.beamlets import BeamletArray
from bench.errors import ParameterError
from bench.flows import Flow, advect
from bench.geometry import FIMicGeometry
from bench.problem import EvalGrid


@dataclass(frozen=True)
class SynthesisParams:
    """Parameters every synthetic dataset shares (defaults: thesis Table 3.2, Appendix 1).

    Dataset plug-ins extend this with their flow parameters and instants.
    """

    seed: int = 0
    batch_points: int = 10_000  # per beamlet and batch (thesis §3.2.1)
    tolerance: float = 0.005  # normalised RMS change that stops sampling (thesis: 0.5 %)
    max_points: int = 400_000  # per beamlet
    beamlet_columns: int = 3  # along x (Table 3.2: 3 × 2)
    beamlet_rows: int = 2  # along y
    beamlet_spacing_um: float = 500.0
    beamlet_fwhm_um: float = 90.0
    beamlet_length_um: float = 1800.0
    grid: int = 256  # ground-truth voxels per axis (thesis §3.2.3)
    blur_sigma_px: float = 0.0  # Gaussian blur of the images, px (0: off)
    map_stride: int = 1  # voxel stride of the exact inverse flow map in x, y (bicubic in between)

    def __post_init__(self) -> None:
        if self.batch_points < 1 or self.max_points < self.batch_points:
            raise ParameterError(f"need 1 ≤ batch_points ≤ max_points (got {self.batch_points}, {self.max_points})")
        if not 0 < self.tolerance < 1:
            raise ParameterError(f"tolerance must lie in (0, 1), not {self.tolerance}")
        if self.grid < 4 or self.blur_sigma_px < 0 or self.map_stride < 1:
            raise ParameterError("need grid ≥ 4, blur_sigma_px ≥ 0 and map_stride ≥ 1")

    def beamlet_array(self) -> BeamletArray:
        return BeamletArray.grid(columns=self.beamlet_columns, rows=self.beamlet_rows,
                                 spacing_um=self.beamlet_spacing_um, fwhm_um=self.beamlet_fwhm_um,
                                 length_um=self.beamlet_length_um)

    def eval_grid(self) -> EvalGrid:
        return EvalGrid((self.grid,) * 3)


@dataclass
class Rendering:
    """Images of one instant: line integrals ∫E dz in µm (float64).

    ``sensor`` is the full sensor (H, W); ``views`` the EI stack (n_views, n, n)
    in ``geometry.view_numbers`` order. ``history`` lists (points per beamlet,
    normalised RMS change) after every batch from the second on.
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
    with tqdm(total=max_batches, desc=label, unit="batch", disable=not progress, leave=False) as bar:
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


def _lattice(n: int, stride: int) -> np.ndarray:
    """Indices 0, stride, 2·stride, … plus the last one n − 1."""
    return np.unique(np.append(np.arange(0, n, stride), n - 1))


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
    and the displacement in between is bicubic-spline interpolated (the mean
    shear of a channel varies along z only, so z is never subsampled).
    """
    nz, ny, nx = grid.shape
    x, y, z = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    out = np.empty(grid.shape, dtype=np.float32)
    moving = flow is not None and t_s != 0.0
    ix = _lattice(nx, stride) if moving else np.arange(nx)
    iy = _lattice(ny, stride) if moving else np.arange(ny)
    if moving and min(len(ix), len(iy)) < 4 and stride > 1:
        raise ParameterError(f"map_stride {stride} leaves fewer than 4 lattice points per axis; lower it")
    for k0 in tqdm(range(0, nz, slab), desc="ground truth", unit="slab", disable=not progress, leave=False):
        zs = z[k0 : k0 + slab]
        zz, yy, xx = np.meshgrid(zs, y[iy], x[ix], indexing="ij")
        lattice = np.stack([xx, yy, zz], axis=-1)
        if not moving:
            out[k0 : k0 + slab] = beamlets.intensity(lattice)
            continue
        origin = advect(flow, lattice.reshape(-1, 3), t_s, 0.0, max_step_s=max_step_s).reshape(lattice.shape)
        if len(ix) == nx and len(iy) == ny:
            out[k0 : k0 + slab] = beamlets.intensity(origin)
            continue
        shift = origin - lattice
        zz, yy, xx = np.meshgrid(zs, y, x, indexing="ij")
        full = np.stack([xx, yy, zz], axis=-1)
        for level in range(len(zs)):
            for c in range(3):
                spline = RectBivariateSpline(y[iy], x[ix], shift[level, :, :, c], kx=3, ky=3)
                full[level, :, :, c] += spline(y, x)
        out[k0 : k0 + slab] = beamlets.intensity(full)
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


@dataclass(frozen=True)
class SyntheticCase:
    """One synthetic dataset: sampling and beamlets (``params``), the flow and the instants.

    ``times_s`` are the instants (the first is t = 0, the beamlets' tagging
    time); ``max_step_s`` bounds the RK4 step; ``flow_info`` is recorded in
    ``meta.json`` (scales, units).
    """

    params: SynthesisParams
    times_s: tuple[float, ...]
    flow: Flow | None = None
    max_step_s: float = float("inf")
    flow_info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.times_s or self.times_s[0] != 0.0 or any(t < 0 for t in self.times_s):
            raise ParameterError(f"instants {self.times_s} must start at t = 0 s and be ≥ 0")
        if self.flow is None and any(t != 0.0 for t in self.times_s):
            raise ParameterError("instants after t = 0 need a flow")

    def transport(self, t_s: float) -> Callable[[np.ndarray], np.ndarray] | None:
        """The forward flow map from t = 0 to ``t_s`` (None at t = 0)."""
        if t_s == 0.0:
            return None
        return lambda points: advect(self.flow, points, 0.0, t_s, max_step_s=self.max_step_s)
