"""Beamlet width: FWHM of x-profiles through the central beamlet at three depths (thesis §3.3, Fig. 4.9)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.core.columns import Column
from bench.core.errors import ParameterError
from bench.scoring.normalise import NormalisationParams, NormalisedMetric
from bench.scoring.profiles import PROFILE_Z_UM, beamlet_at, central_beamlet, line_profile_x, profile_fwhm


@dataclass(frozen=True)
class FWHMParams(NormalisationParams):
    z_um: tuple[float, ...] = PROFILE_Z_UM
    """Depths of the profiles, µm (thesis Fig. 4.9: −700, 0, 700)."""
    search_fwhm: float = 1.5
    """Half-width of the peak search around the nominal beamlet centre, in nominal FWHMs."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.search_fwhm > 0:
            raise ParameterError(f"fwhm.search_fwhm must be positive, not {self.search_fwhm}")


def column(z_um: float, *, truth: bool = False) -> str:
    """Result column of the FWHM at depth ``z_um``: ``fwhm_um_z-700`` or ``fwhm_truth_um_z-700``."""
    return f"fwhm{'_truth' if truth else ''}_um_z{z_um:g}"


class FWHM(NormalisedMetric):
    """FWHM (µm) of the reconstructed and the true beamlet along x.

    The profile runs along x through the beamlet nearest the axis, at its
    centre advected by the true flow at t₁ (``bench.scoring.profiles.beamlet_at``),
    through the actual peak found within ±``search_fwhm`` nominal FWHMs of
    that centre.
    Values are NaN where the depth lies outside the grid, no peak is found or
    the profile never falls to half maximum.
    """

    name = "fwhm"
    description = "FWHM of x-profiles through the central beamlet at z = −700, 0, 700 µm"
    Params = FWHMParams

    def columns(self) -> tuple[Column, ...]:
        return tuple(
            Column(column(z, truth=truth), f"FWHM{' of the truth' if truth else ''} at z = {z:g} µm", "µm",
                   "none", nan_ok=True, digits=".1f")
            for z in self.params.z_um for truth in (False, True)
        )

    def compare(self, v: np.ndarray, t: np.ndarray, scoring, instant: int) -> dict[str, float]:
        beamlet = central_beamlet(scoring.truth.beamlets)
        values: dict[str, float] = {}
        for z in self.params.z_um:
            for truth, volume in ((False, v), (True, t)):
                width = math.nan
                if beamlet is not None:
                    moved = beamlet_at(scoring.truth, beamlet, instant, z)
                    x, profile = line_profile_x(volume, scoring.grid, y_um=moved.y_um, z_um=z)
                    width = profile_fwhm(x, profile, moved, search_fwhm=self.params.search_fwhm)
                values[column(z, truth=truth)] = width
        return values
