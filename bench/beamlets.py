"""The tagged MTV beamlets at t = 0: analytic intensity and Monte Carlo samples.

Each beamlet is a line along z with a Gaussian transverse profile,
E₀ = exp(−r²/(2σ²)) with σ = FWHM/(2√(2 ln 2)), uniform over its length
(thesis §3.2, Table 3.2: 3 × 2 beamlets, 500 µm apart, FWHM 90 µm, length
1800 µm). The peak intensity of every beamlet is 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.errors import ParameterError
from bench.problem import Beamlet

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))  # 2.3548


def sigma_um(beamlet: Beamlet) -> float:
    """Standard deviation of the beamlet's Gaussian profile, µm."""
    return beamlet.fwhm_um / FWHM_PER_SIGMA


@dataclass(frozen=True)
class BeamletArray:
    """Beamlets along z over ``z_range_um`` = (z_min, z_max)."""

    beamlets: tuple[Beamlet, ...]
    z_range_um: tuple[float, float] = (-900.0, 900.0)

    def __post_init__(self) -> None:
        z0, z1 = self.z_range_um
        if not self.beamlets:
            raise ParameterError("a beamlet array needs at least one beamlet")
        if not z1 > z0:
            raise ParameterError(f"beamlet z range {self.z_range_um} µm is empty: give z_min < z_max")
        if any(not b.fwhm_um > 0 for b in self.beamlets):
            raise ParameterError("beamlet FWHM must be > 0 µm")

    @classmethod
    def grid(
        cls,
        *,
        columns: int = 3,
        rows: int = 2,
        spacing_um: float = 500.0,
        fwhm_um: float = 90.0,
        length_um: float = 1800.0,
    ) -> "BeamletArray":
        """``columns`` (x) × ``rows`` (y) beamlets ``spacing_um`` apart, centred on the axis.

        Defaults are thesis Table 3.2. Beamlets are ordered row-major (y, then x).
        """
        if columns < 1 or rows < 1 or spacing_um <= 0 or length_um <= 0:
            raise ParameterError(
                f"beamlet grid needs columns, rows ≥ 1 and spacing, length > 0 µm "
                f"(got {columns}, {rows}, {spacing_um}, {length_um})"
            )
        xs = (np.arange(columns) - (columns - 1) / 2) * spacing_um
        ys = (np.arange(rows) - (rows - 1) / 2) * spacing_um
        beamlets = tuple(Beamlet(float(x), float(y), float(fwhm_um)) for y in ys for x in xs)
        return cls(beamlets, (-length_um / 2, length_um / 2))

    @property
    def length_um(self) -> float:
        return self.z_range_um[1] - self.z_range_um[0]

    def volume_um3(self, beamlet: Beamlet) -> float:
        """Integral of E₀ over one beamlet, 2πσ²·length (µm³)."""
        return 2.0 * math.pi * sigma_um(beamlet) ** 2 * self.length_um

    def intensity(self, points_um: np.ndarray) -> np.ndarray:
        """E₀ at points (..., 3) of (x, y, z) in µm; zero outside the z range."""
        p = np.asarray(points_um, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        total = np.zeros(p.shape[:-1])
        for b in self.beamlets:
            r2 = (x - b.x_um) ** 2 + (y - b.y_um) ** 2
            total += np.exp(-r2 / (2.0 * sigma_um(b) ** 2))
        z0, z1 = self.z_range_um
        return np.where((z >= z0) & (z <= z1), total, 0.0)

    def sample(self, beamlet: Beamlet, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points (n, 3) in µm distributed as E₀ of one beamlet."""
        s = sigma_um(beamlet)
        xy = rng.standard_normal((n, 2)) * s + (beamlet.x_um, beamlet.y_um)
        z = rng.uniform(*self.z_range_um, size=n)
        return np.column_stack([xy, z])
