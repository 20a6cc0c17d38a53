"""Tag physics between instants: molecular diffusion widens the beamlets, the signal decays.

A Gaussian line of tags diffusing with coefficient D keeps its mass while
its variance grows, σ(t)² = σ₀² + 2Dt, so its peak falls by σ₀²/σ(t)²;
the signal (bright tags: their emission; bleached tags: the contrast)
decays by ``signal_ratio_t1`` from t₀ to t₁, exponentially in t. Diffusion
is applied at t = 0 and the widened beamlets are then advected (the order
matters only to O(2DΔt/σ²) · strain). Renderers and the ground truth use the
same :func:`tagged` state, so the truth follows the widening and the decay.

Rhodamine 6G in water at 25 °C: D = 4.14·10⁻¹⁰ m²/s (Gendron et al.,
J. Fluoresc. 18, 2008; :data:`bench.simulation.presets.RHODAMINE_6G_DIFFUSION_UM2_S`).
"""

from __future__ import annotations

import math
from dataclasses import replace

from bench.simulation.beamlets import FWHM_PER_SIGMA, BeamletArray, sigma_um
from bench.core.errors import ParameterError


def tagged(beamlets: BeamletArray, t_s: float, *, diffusion_um2_s: float, signal_ratio_t1: float,
           t1_s: float) -> tuple[BeamletArray, float]:
    """The beamlets at t = 0 widened to ``t_s``, and the amplitude of their (peak-1) profile.

    ``t1_s`` is the second instant, where the signal is ``signal_ratio_t1`` of the first.
    """
    if diffusion_um2_s > 0 and len({b.fwhm_um for b in beamlets.beamlets}) > 1:
        raise ParameterError("diffusion is modelled for beamlets of one FWHM; set diffusion_um2_s=0")
    sigma0 = sigma_um(beamlets.beamlets[0])
    sigma_t = math.sqrt(sigma0**2 + 2 * diffusion_um2_s * t_s)
    widened = tuple(replace(b, fwhm_um=FWHM_PER_SIGMA * sigma_t) for b in beamlets.beamlets) \
        if sigma_t != sigma0 else beamlets.beamlets
    decay = signal_ratio_t1 ** (t_s / t1_s) if t1_s > 0 else 1.0
    return BeamletArray(widened, beamlets.z_range_um), decay * (sigma0 / sigma_t) ** 2
