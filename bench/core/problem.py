"""What a reconstruction method receives (``Problem``) and returns (``Reconstruction``).

Volumes are numpy arrays indexed ``[z, y, x]`` (C order), float32. World
coordinates are in µm with the origin at the centre of the measurement box.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from bench.core.errors import DatasetError
from bench.core.geometry import FIMicGeometry

# docs/architecture.md §2: x, y ∈ [−768, 768] µm, z ∈ [−900, 900] µm (beamlet length = H).
DEFAULT_BOUNDS_UM = ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))


@dataclass(frozen=True)
class EvalGrid:
    """A regular grid of voxel centres over a box; ``shape`` is (nz, ny, nx).

    ``bounds_um`` is ((x0, x1), (y0, y1), (z0, z1)): the box edges, so voxel
    i of an axis with n voxels has its centre at x0 + (i + ½)·(x1 − x0)/n.
    """

    shape: tuple[int, int, int]
    bounds_um: tuple[tuple[float, float], ...] = DEFAULT_BOUNDS_UM

    def axis_um(self, axis: str) -> np.ndarray:
        """Voxel-centre coordinates along ``'x'``, ``'y'`` or ``'z'`` in µm."""
        i = "xyz".index(axis)
        n = self.shape[2 - i]
        lo, hi = self.bounds_um[i]
        return lo + (np.arange(n) + 0.5) * (hi - lo) / n

    def fractional_index(self, axis: str, coordinate_um):
        """Fractional voxel index of ``coordinate_um`` (µm, a number or an array) along ``'x'``, ``'y'`` or
        ``'z'``: voxel centres at the integers."""
        i = "xyz".index(axis)
        lo, hi = self.bounds_um[i]
        return (np.asarray(coordinate_um, dtype=np.float64) - lo) / (hi - lo) * self.shape[2 - i] - 0.5

    def voxel_coordinates(self, points_um: np.ndarray) -> np.ndarray:
        """Fractional (z, y, x) indices (3, ...) of points (..., 3) (x, y, z) µm, as
        ``scipy.ndimage.map_coordinates`` takes them."""
        points = np.asarray(points_um, dtype=np.float64)
        return np.stack([self.fractional_index(axis, points[..., 2 - k]) for k, axis in enumerate("zyx")])

    @property
    def spacing_um(self) -> tuple[float, float, float]:
        """Voxel pitch (dx, dy, dz) in µm."""
        return tuple((hi - lo) / n for (lo, hi), n in zip(self.bounds_um, self.shape[::-1]))

    def points_um(self, z_slices: slice = slice(None)) -> np.ndarray:
        """The voxel centres of the z slices ``z_slices`` (all by default) as an array (nz', ny, nx, 3) of
        (x, y, z) in µm."""
        z, y, x = np.meshgrid(self.axis_um("z")[z_slices], self.axis_um("y"), self.axis_um("x"), indexing="ij")
        return np.stack([x, y, z], axis=-1)

    def z_blocks(self, slices: int = 16) -> list[slice]:
        """The z axis in consecutive blocks of at most ``slices`` slices: a whole-grid computation done block by
        block holds one block's points (at 532 × 454 × 454, 16 slices: 79 MB of float64 points, not 2.6 GB)."""
        return [slice(k, min(k + slices, self.shape[0])) for k in range(0, self.shape[0], slices)]


@dataclass(frozen=True)
class Beamlet:
    """A tagged line at t = 0 with a Gaussian profile of FWHM ``fwhm_um`` across its axis.

    The axis passes through (x_um, y_um) at the depth ``z_centre_um`` (the
    middle of ``z_range_um``, or z = 0 without one) and is inclined by
    ``tilt_deg`` to the optical axis z, towards the azimuth ``azimuth_deg``
    (from +x towards +y). ``z_range_um`` is the z extent of the axis (its
    ends); None leaves it to the beamlet array (thesis: z ∈ [−900, 900] µm).
    Defaults: a line along z (thesis Table 3.2).
    """

    x_um: float
    y_um: float
    fwhm_um: float = 90.0
    tilt_deg: float = 0.0
    azimuth_deg: float = 0.0
    z_range_um: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.z_range_um is not None:  # JSON gives a list
            object.__setattr__(self, "z_range_um", (float(self.z_range_um[0]), float(self.z_range_um[1])))

    @property
    def z_centre_um(self) -> float:
        """Depth at which the axis passes through (x_um, y_um), µm."""
        return 0.0 if self.z_range_um is None else 0.5 * (self.z_range_um[0] + self.z_range_um[1])

    @property
    def direction(self) -> np.ndarray:
        """Unit vector (3,) along the axis, pointing to +z."""
        tilt, azimuth = np.radians(self.tilt_deg), np.radians(self.azimuth_deg)
        return np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])

    @property
    def length_um(self) -> float:
        """Length of the axis between its ends, µm (inf without a z range)."""
        if self.z_range_um is None:
            return float("inf")
        return (self.z_range_um[1] - self.z_range_um[0]) / float(np.cos(np.radians(self.tilt_deg)))

    def centre_um(self, z_um: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
        """(x, y) of the axis at depth ``z_um`` (µm, scalar or array) at t = 0."""
        d = self.direction
        dz = np.asarray(z_um, dtype=np.float64) - self.z_centre_um
        x, y = self.x_um + dz * d[0] / d[2], self.y_um + dz * d[1] / d[2]
        return (float(x), float(y)) if np.ndim(z_um) == 0 else (x, y)


@dataclass
class Problem:
    """Everything a method needs to reconstruct one dataset, and nothing of its truth.

    ``images`` is (n_instants, n_views, h, w) float32, one elemental image per
    view in ``geometry.view_numbers`` order, binned as ``geometry.binning``
    says. ``meta`` holds the recording's imaging metadata only (no flow, no
    beamlet positions); the ground truth stays with the engine
    (:class:`bench.core.truth.Truth`).
    """

    dataset: str
    geometry: FIMicGeometry
    images: np.ndarray
    times_s: np.ndarray
    eval_grid: EvalGrid
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n_views = len(self.geometry.view_numbers)
        if self.images.ndim != 4 or self.images.shape[1] != n_views:
            raise DatasetError(
                f"images have shape {self.images.shape}; expected (instants, {n_views} views, h, w)"
            )
        if len(self.times_s) != self.images.shape[0]:
            raise DatasetError(f"{len(self.times_s)} instants in times_s but {self.images.shape[0]} in images")

    @property
    def n_instants(self) -> int:
        return len(self.times_s)

    @property
    def dt_s(self) -> float:
        """Time between the first two instants, s (0 for a single instant)."""
        return float(self.times_s[1] - self.times_s[0]) if self.n_instants > 1 else 0.0


@dataclass
class Reconstruction:
    """What a method returns: one volume per instant on the problem's eval grid.

    ``history`` holds the method's own diagnostics, a tidy table with at least
    the columns ``iteration``, ``wall_s`` and ``instant`` plus e.g. ``loss`` /
    ``residual``; the engine joins the scores of the reported iterates to it.

    ``displacement_um`` is the motion a joint scalar-and-motion method reports
    (None for the others): float32 (n_instants − 1, nz, ny, nx, 3), for each
    pair i → i + 1 the displacement (dx, dy, dz) in µm of the material found at
    each voxel centre at instant i (forward, Eulerian at t_i). Its grid spans
    the eval grid's box; it may be coarser than the eval grid (the engine
    interpolates it trilinearly between voxel centres).
    """

    volumes: np.ndarray
    history: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["iteration", "wall_s", "instant"]))
    iterations: int = 0
    device: str = "cpu"
    info: dict[str, Any] = field(default_factory=dict)
    displacement_um: np.ndarray | None = None
