"""The tagged MTV beamlets at t = 0: analytic intensity and Monte Carlo samples.

Each beamlet is a straight segment with a Gaussian profile across its axis,
E₀ = exp(−r⊥²/(2σ²)) with σ = FWHM/(2√(2 ln 2)) and r⊥ the distance from
the axis, uniform along the axis between two end faces normal to it (thesis
§3.2, Table 3.2: 3 × 2 beamlets along z, 500 µm apart, FWHM 90 µm, length
1800 µm). The peak intensity of every beamlet is 1; where beamlets cross,
their intensities add.

Layouts (:meth:`BeamletArray.grid`): ``parallel``, a grid of parallel
beamlets, optionally tilted to the optical axis; ``crossing``, the same grid
plus a second family turned by a crossing angle about the horizontal axis
normal to the tilt's azimuth, as in grid MTV: the two families meet at
point-like crossings (:meth:`BeamletArray.crossings_um`).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from bench.core.errors import ParameterError
from bench.core.problem import Beamlet

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))  # 2.3548
LAYOUTS = ("parallel", "crossing")


def sigma_um(beamlet: Beamlet) -> float:
    """Standard deviation of the beamlet's Gaussian profile, µm."""
    return beamlet.fwhm_um / FWHM_PER_SIGMA


def _axis_range(beamlet: Beamlet) -> tuple[float, float]:
    """Arc length (s0, s1) of the two ends along the axis from the anchor (x_um, y_um, z_centre_um), µm."""
    z0, z1 = beamlet.z_range_um
    cos_tilt = beamlet.direction[2]
    return (z0 - beamlet.z_centre_um) / cos_tilt, (z1 - beamlet.z_centre_um) / cos_tilt


def normals(beamlet: Beamlet) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors normal to the axis: in the tilt plane and horizontal (x̂, ŷ for tilt 0, azimuth 0)."""
    tilt, azimuth = math.radians(beamlet.tilt_deg), math.radians(beamlet.azimuth_deg)
    e1 = np.array([math.cos(tilt) * math.cos(azimuth), math.cos(tilt) * math.sin(azimuth), -math.sin(tilt)])
    e2 = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
    return e1, e2


def anchor_um(beamlet: Beamlet) -> np.ndarray:
    """The axis point (x_um, y_um, z_centre_um) (3,), µm."""
    return np.array([beamlet.x_um, beamlet.y_um, beamlet.z_centre_um])


def ends_um(beamlet: Beamlet) -> np.ndarray:
    """The two ends of the axis (2, 3), µm."""
    return anchor_um(beamlet) + np.outer(_axis_range(beamlet), beamlet.direction)


@njit(cache=True, nogil=True)
def _intensity(x: np.ndarray, y: np.ndarray, z: np.ndarray, anchors: np.ndarray, axes: np.ndarray,
               ranges: np.ndarray, scales: np.ndarray, out: np.ndarray) -> None:
    """out[p] = Σ_b exp(scale_b·r⊥²) over the beamlets b whose ends enclose the point's arc length along b."""
    for p in range(x.size):
        total = 0.0
        for b in range(anchors.shape[0]):
            dx, dy, dz = x[p] - anchors[b, 0], y[p] - anchors[b, 1], z[p] - anchors[b, 2]
            s = dx * axes[b, 0] + dy * axes[b, 1] + dz * axes[b, 2]
            if ranges[b, 0] <= s <= ranges[b, 1]:
                exponent = scales[b] * (dx * dx + dy * dy + dz * dz - s * s)
                if exponent > -30.0:
                    total += math.exp(exponent)
        out[p] = total


@dataclass(frozen=True)
class BeamletArray:
    """Beamlets; those without their own ``z_range_um`` get ``z_range_um`` = (z_min, z_max).

    After construction every beamlet carries its z range and ``z_range_um``
    is their union.
    """

    beamlets: tuple[Beamlet, ...]
    z_range_um: tuple[float, float] = (-900.0, 900.0)

    def __post_init__(self) -> None:
        if not self.beamlets:
            raise ParameterError("a beamlet array needs at least one beamlet")
        filled = tuple(b if b.z_range_um is not None else replace(b, z_range_um=tuple(self.z_range_um))
                       for b in self.beamlets)
        for b in filled:
            if not b.fwhm_um > 0:
                raise ParameterError("beamlet FWHM must be > 0 µm")
            if not abs(b.tilt_deg) < 90.0:
                raise ParameterError(f"beamlet tilt {b.tilt_deg}° must lie in (−90°, 90°): a beamlet at 90° or more "
                                     f"to the optical axis is not seen along it; lower beamlet_tilt_deg "
                                     f"(and crossing_angle_deg)")
            if not b.z_range_um[1] > b.z_range_um[0]:
                raise ParameterError(f"beamlet z range {b.z_range_um} µm is empty: give z_min < z_max")
        object.__setattr__(self, "beamlets", filled)
        object.__setattr__(self, "z_range_um", (min(b.z_range_um[0] for b in filled),
                                                max(b.z_range_um[1] for b in filled)))

    @classmethod
    def grid(
        cls,
        *,
        columns: int = 3,
        rows: int = 2,
        spacing_um: float = 500.0,
        fwhm_um: float = 90.0,
        length_um: float = 1800.0,
        tilt_deg: float = 0.0,
        azimuth_deg: float = 0.0,
        centre_um: tuple[float, float, float] = (0.0, 0.0, 0.0),
        layout: str = "parallel",
        crossing_angle_deg: float = 30.0,
        crossing_shift_um: float = 0.0,
    ) -> "BeamletArray":
        """``columns`` (x) × ``rows`` (y) beamlets ``spacing_um`` apart whose axes cross the depth
        ``centre_um[2]`` on a grid centred at ``centre_um[:2]``.

        Each is ``length_um`` long along its axis, centred on that depth, and
        tilted by ``tilt_deg`` towards ``azimuth_deg``. Defaults are thesis
        Table 3.2. ``layout = "crossing"`` adds a second family, tilted by
        ``tilt_deg + crossing_angle_deg`` in the same azimuth and anchored
        ``crossing_shift_um`` further along it, so that beamlet i of both
        families crosses at the anchor when the shift is 0. Beamlets are
        ordered row-major (y, then x), the first family first.
        """
        if columns < 1 or rows < 1 or spacing_um <= 0 or length_um <= 0:
            raise ParameterError(
                f"beamlet grid needs columns, rows ≥ 1 and spacing, length > 0 µm "
                f"(got {columns}, {rows}, {spacing_um}, {length_um})"
            )
        if layout not in LAYOUTS:
            raise ParameterError(f"beamlet layout {layout!r} is unknown; use one of {', '.join(LAYOUTS)}")
        cx, cy, cz = centre_um
        xs = cx + (np.arange(columns) - (columns - 1) / 2) * spacing_um
        ys = cy + (np.arange(rows) - (rows - 1) / 2) * spacing_um
        families = [(tilt_deg, 0.0)]
        if layout == "crossing":
            if not 0.0 < abs(crossing_angle_deg) < 180.0:
                raise ParameterError(f"crossing angle {crossing_angle_deg}° leaves the two families parallel; "
                                     f"give 0 < |crossing_angle_deg| < 180")
            families.append((tilt_deg + crossing_angle_deg, crossing_shift_um))
        beamlets = []
        azimuth = math.radians(azimuth_deg)
        for tilt, shift in families:
            half_z = 0.5 * length_um * math.cos(math.radians(tilt))
            beamlets += [Beamlet(float(x + shift * math.cos(azimuth)), float(y + shift * math.sin(azimuth)),
                                 float(fwhm_um), float(tilt), float(azimuth_deg), (cz - half_z, cz + half_z))
                         for y in ys for x in xs]
        return cls(tuple(beamlets))

    def volume_um3(self, beamlet: Beamlet) -> float:
        """Integral of E₀ over one beamlet, 2πσ²·length (µm³)."""
        return 2.0 * math.pi * sigma_um(beamlet) ** 2 * beamlet.length_um

    def intensity(self, points_um: np.ndarray) -> np.ndarray:
        """E₀ at points (..., 3) of (x, y, z) in µm; float64 (float32 for float32 points)."""
        p = np.asarray(points_um)
        return self.intensity_xyz(p[..., 0], p[..., 1], p[..., 2])

    def intensity_xyz(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, *, ends: bool = True) -> np.ndarray:
        """E₀ at the points with coordinate arrays ``x``, ``y``, ``z`` (µm, broadcastable).

        float32 when all three are float32 (inputs rounded to about 10⁻⁴ µm), else float64. Terms below
        e⁻³⁰ of a beamlet's peak are left out. ``ends=False``: as if the beamlets had no ends.
        """
        dtype = np.float32 if all(np.asarray(a).dtype == np.float32 for a in (x, y, z)) else np.float64
        x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=dtype) for a in (x, y, z)))
        out = np.empty(x.shape, dtype=dtype)
        anchors, axes, ranges, scales = self._kernel_arrays
        if not ends:
            ranges = np.full_like(ranges, np.inf) * [-1.0, 1.0]
        _intensity(x.ravel(), y.ravel(), z.ravel(), anchors, axes, ranges, scales, out.reshape(-1))
        return out

    @functools.cached_property
    def _kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """Per beamlet: anchor (3), axis (3), arc-length range of its ends (2), −1/(2σ²)."""
        return (np.array([anchor_um(b) for b in self.beamlets]), np.array([b.direction for b in self.beamlets]),
                np.array([_axis_range(b) for b in self.beamlets]),
                np.array([-0.5 / sigma_um(b) ** 2 for b in self.beamlets]))

    def sample(self, beamlet: Beamlet, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points (n, 3) in µm distributed as E₀ of one beamlet."""
        across = rng.standard_normal((n, 2)) * sigma_um(beamlet)
        along = rng.uniform(*_axis_range(beamlet), size=n)
        e1, e2 = normals(beamlet)
        return anchor_um(beamlet) + np.outer(along, beamlet.direction) + np.outer(across[:, 0], e1) \
            + np.outer(across[:, 1], e2)

    def crossings_um(self) -> np.ndarray:
        """Points (n, 3) µm where the axes of two beamlets meet between their ends (empty for parallel ones)."""
        found = []
        for a, b in itertools.combinations(self.beamlets, 2):
            da, db = a.direction, b.direction
            normal = np.cross(da, db)
            norm = float(np.linalg.norm(normal))
            if norm < 1e-9:
                continue
            gap = anchor_um(b) - anchor_um(a)
            if abs(float(gap @ normal)) / norm > 1e-6 * max(1.0, float(np.linalg.norm(gap))):
                continue  # skew axes
            # a₀ + s·da = b₀ + u·db, solved in the plane of both axes.
            s = float(np.cross(gap, db) @ normal) / norm**2
            u = float(np.cross(gap, da) @ normal) / norm**2
            (sa0, sa1), (sb0, sb1) = _axis_range(a), _axis_range(b)
            if sa0 <= s <= sa1 and sb0 <= u <= sb1:
                found.append(anchor_um(a) + s * da)
        return np.array(found).reshape(-1, 3)
