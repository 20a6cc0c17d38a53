"""MART: multiplicative algebraic reconstruction, the Tomo-PIV standard.

Per view block n (Elsinga et al. 2006; Herman & Lent 1976)::

    x ← x · exp(μ · A_nᵀ log(b_n / A_n x))

The bilinear weights of the shift-and-add projector sum to 1 per voxel and
view, so A_nᵀ log(·) is the weighted mean log ratio of the voxel's pixels.
The images are first prepared as Tomo-PIV does
(:mod:`bench.recon.image_preparation`: a Gaussian smoothing of σ = 3 sensor
pixels; optionally each view's background level plus k robust σ taken off,
negatives clipped). Start (MLOS-style): a uniform volume carrying the measured total
intensity, with every voxel seen by a zero pixel in any view set to 0. Ratios are
guarded by ε = 10⁻⁶·max(b) in numerator and denominator, so
A_nᵀ log(·) ≤ ln(1 + max(b)/ε) ≈ 13.8 and the exponential never overflows.

References
----------
G. E. Elsinga et al., "Tomographic particle image velocimetry", Exp. Fluids 41 (2006).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from bench.core.errors import ParameterError
from bench.core.problem import Problem
from bench.recon.classical import ClassicalMethod, ClassicalParams, uniform_level
from bench.recon.image_preparation import tomo_piv_prepared
from bench.recon.projector import ShiftAddProjector

_EPS_OF_PEAK = 1e-6


@dataclass(frozen=True)
class MARTParams(ClassicalParams):
    """MART settings; μ = 1 and a handful of sweeps as in Elsinga et al. (2006)."""

    iterations: int = 20
    """Most sweeps over all views per instant (the held-out pixels stop it earlier)."""
    relaxation: float = 1.0
    """MART exponent μ, in (0, 1]."""
    eval_every: int = 1
    """Hand the volumes to the engine for scoring every this many iterations."""
    smoothing_px: float = 3.0
    """Gaussian σ of the image smoothing, in unbinned sensor pixels (0: none). Tomo-PIV smooths 2-3 px
    particles with a 3 × 3 Gaussian; a 90 µm tag spans 27 px at full resolution, and σ = 3 px widens it by
    under 5 % (docs/decisions.md, "MART at full resolution")."""
    threshold_sigma: float | None = None
    """Tomo-PIV's intensity threshold: each view loses its background level plus this many robust σ of it, and
    what falls below is 0 (none, the default: the smoothed images as recorded; a threshold of 2σ cost MART
    velocity at both sizes, docs/decisions.md)."""

    relaxation_bound: ClassVar[tuple[float, bool]] = (1.0, True)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.smoothing_px >= 0:
            raise ParameterError(f"mart.smoothing_px must be ≥ 0 sensor px, not {self.smoothing_px}")
        if self.threshold_sigma is not None and not self.threshold_sigma >= 0:
            raise ParameterError(f"mart.threshold_sigma must be ≥ 0 (or none), not {self.threshold_sigma}")


class MART(ClassicalMethod):
    name = "mart"
    description = "Multiplicative ART per view block with MLOS start (Tomo-PIV standard)"
    Params = MARTParams
    profiles = {"quick": {"iterations": 20}, "paper": {}}  # most iterations: the held-out pixels stop it

    def fitting_data(self, problem: Problem, projector: ShiftAddProjector
                     ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
        """The recorded images prepared as Tomo-PIV does (module docstring), held-out pixels left independent."""
        images, masks = super().fitting_data(problem, projector)
        sigma = self.params.smoothing_px / problem.geometry.binning
        return [tomo_piv_prepared(b, m, sigma, self.params.threshold_sigma) for b, m in zip(images, masks)], masks

    def start(self, projector: ShiftAddProjector, images: np.ndarray, keep: np.ndarray | None
              ) -> tuple[np.ndarray, dict]:
        dark = (images <= 0) if keep is None else (images <= 0) & (keep > 0)  # a held-out pixel says nothing
        touched = projector.adjoint(dark.astype(np.float32)) > 0
        seen = projector.ones_adjoint > 0
        volume = np.where(seen & ~touched, uniform_level(projector, images, keep), 0).astype(np.float32)
        peak = float((images if keep is None else images * keep).max())
        eps = np.float32(_EPS_OF_PEAK * peak if peak > 0 else 1.0)
        return volume, {"eps": eps, "buffer": np.empty(projector.shape, dtype=np.float32), "keep": keep}

    def iterate(self, projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray, state: dict) -> np.ndarray:
        eps, buffer = state["eps"], state["buffer"]
        mu = np.float32(self.params.relaxation)
        for n in range(projector.n_views):
            # μ·A_nᵀ(·) = A_nᵀ(μ·): the exponent is scaled on the image, not on the volume (one pass less).
            log_ratio = mu * np.log((images[n] + eps) / (projector.forward_view(volume, n) + eps))
            if state["keep"] is not None:
                log_ratio *= state["keep"][n]  # a held-out pixel's ratio counts as 1
            projector.adjoint_view(log_ratio, n, out=buffer)
            # torch's exp is SIMD-vectorised and multi-threaded (numpy's runs on one core, numba's calls
            # libm per element): the update takes half the time of numpy's at paper size on 2 cores.
            factor = torch.from_numpy(buffer).exp_()
            torch.from_numpy(volume).mul_(factor)
        return volume
