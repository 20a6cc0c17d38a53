"""The camera: photons to 16-bit counts, and counts back to photoelectrons.

A pixel that receives λ photons on average holds
e = min(Poisson(QE·λ), full well) photoelectrons; the read-out adds Gaussian
noise of σ_r e⁻ and the ADC writes counts = round(offset + gain·(e + read)),
clipped to [0, saturation], saturation = min(2^bits − 1, offset + gain·full
well). Expected counts offset + gain·QE·λ, variance gain²·(QE·λ + σ_r²) + 1/12
(quantisation) below saturation. The defaults are a typical scientific CMOS
camera (docs/imaging.md): QE 0.82 at 560 nm, 1.4 e⁻ rms read noise,
30 000 e⁻ full well, 16 bit, offset 100 counts, 2.17 counts per e⁻
(16 bits over the full well).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bench.core.errors import ParameterError


@dataclass(frozen=True)
class Camera:
    """Noise and digitisation of one sensor; counts are what the TIFFs hold."""

    quantum_efficiency: float = 0.82  # e⁻ per photon
    read_noise_e: float = 1.4  # rms, e⁻
    dark_offset_counts: float = 100.0
    gain_counts_per_e: float = 2.17
    bit_depth: int = 16
    full_well_e: float = 30_000.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.quantum_efficiency) and 0 < self.quantum_efficiency <= 1):
            raise ParameterError(f"quantum_efficiency must lie in (0, 1] e⁻/photon, not {self.quantum_efficiency}")
        if not (math.isfinite(self.read_noise_e) and self.read_noise_e >= 0):
            raise ParameterError(f"read_noise_e must be a finite number ≥ 0 e⁻, not {self.read_noise_e}")
        if not (math.isfinite(self.gain_counts_per_e) and self.gain_counts_per_e > 0):
            raise ParameterError(f"gain_counts_per_e must be a finite number > 0, not {self.gain_counts_per_e}")
        if not (math.isfinite(self.full_well_e) and self.full_well_e > 0):
            raise ParameterError(f"full_well_e must be a finite number > 0 e⁻, not {self.full_well_e}")
        if isinstance(self.bit_depth, bool) or self.bit_depth != int(self.bit_depth) or not 8 <= self.bit_depth <= 16:
            raise ParameterError(f"bit_depth must be an integer from 8 to 16 (16-bit TIFFs), not {self.bit_depth}")
        if not (math.isfinite(self.dark_offset_counts) and self.dark_offset_counts >= 0):
            raise ParameterError(f"dark_offset_counts must be a finite number ≥ 0, not {self.dark_offset_counts}")
        if self.saturation_counts <= self.dark_offset_counts:
            raise ParameterError(
                f"saturation ({self.saturation_counts} counts: {self.bit_depth} bits, full well × gain) is not above "
                f"the dark offset {self.dark_offset_counts:g}; lower dark_offset_counts or raise bit_depth")

    @property
    def max_counts(self) -> int:
        """Largest value the ADC writes, 2^bits − 1."""
        return 2 ** int(self.bit_depth) - 1

    @property
    def saturation_counts(self) -> float:
        """Counts of a full pixel: min(2^bits − 1, offset + gain·full well)."""
        return min(float(self.max_counts), self.dark_offset_counts + self.gain_counts_per_e * self.full_well_e)

    @property
    def counts_per_photon(self) -> float:
        """Mean counts above the offset per incident photon, QE·gain."""
        return self.quantum_efficiency * self.gain_counts_per_e

    def expose(self, photons: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Counts (uint16, same shape) of one exposure to the mean photon numbers ``photons`` (≥ 0)."""
        electrons = np.minimum(rng.poisson(self.quantum_efficiency * np.asarray(photons, dtype=np.float64)),
                               self.full_well_e).astype(np.float64)
        if self.read_noise_e > 0:
            electrons += rng.normal(0.0, self.read_noise_e, size=electrons.shape)
        counts = np.rint(self.dark_offset_counts + self.gain_counts_per_e * electrons)
        return np.clip(counts, 0, self.saturation_counts).astype(np.uint16)

    def mean_counts(self, photons: np.ndarray) -> np.ndarray:
        """Expected counts below saturation, offset + gain·QE·λ."""
        return self.dark_offset_counts + self.counts_per_photon * np.asarray(photons, dtype=np.float64)

    def variance_counts(self, photons: np.ndarray) -> np.ndarray:
        """Variance of the counts below saturation, gain²·(QE·λ + σ_r²) + 1/12."""
        electrons = self.quantum_efficiency * np.asarray(photons, dtype=np.float64)
        return self.gain_counts_per_e**2 * (electrons + self.read_noise_e**2) + 1 / 12

    def electrons(self, counts: np.ndarray) -> np.ndarray:
        """Photoelectrons (float32) of stored counts: (counts − offset)/gain."""
        return ((np.asarray(counts, dtype=np.float32) - np.float32(self.dark_offset_counts))
                / np.float32(self.gain_counts_per_e))

    def to_meta(self) -> dict[str, Any]:
        return {"model": "camera", **asdict(self), "saturation_counts": self.saturation_counts}


def from_meta(camera: dict[str, Any]) -> Camera:
    """The camera of a ``meta["camera"]`` entry."""
    fields = Camera.__dataclass_fields__
    return Camera(**{k: v for k, v in camera.items() if k in fields})
