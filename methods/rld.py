"""RLD: Richardson-Lucy deconvolution, i.e. ML-EM for Poisson data.

All views at once (Richardson 1972; Lucy 1974; Shepp & Vardi 1982)::

    x ← x · (Aᵀ(b / A x) / Aᵀ·1)^λ

λ = 1 is the classical multiplicative update (monotone in the Poisson
likelihood); the projector may include a Gaussian PSF in A and Aᵀ:
``psf = "fixed"`` uses σ = ``psf_sigma_px`` EI pixels, ``"focus"`` the
dataset's PSF model at focus (``problem.meta["psf"]``, :mod:`bench.core.optics`)
for every slice, ``"model"`` its depth-dependent σ per view and slice.
Start: a uniform volume carrying the measured total intensity; voxels no
view sees are 0. Pixels with A x = 0 contribute no
ratio (every voxel behind them is already 0).

References
----------
L. A. Shepp and Y. Vardi, "Maximum likelihood reconstruction for emission
tomography", IEEE Trans. Med. Imaging 1 (1982).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.recon.classical import ClassicalMethod, ClassicalParams, multiplicative_update, reciprocal, uniform_level
from bench.core.errors import ParameterError
from bench.core.optics import psf_sigma_px
from bench.core.problem import Problem
from bench.recon.projector import ShiftAddProjector

PSF_CHOICES = ("fixed", "focus", "model")


@dataclass(frozen=True)
class RLDParams(ClassicalParams):
    """RLD settings; ML-EM converges slowly, so it takes more sweeps than MART/SART."""

    iterations: int = 80
    """Most multiplicative updates over all views per instant (the held-out pixels stop it earlier)."""
    relaxation: float = 1.0
    """Exponent λ of the update factor, in (0, 2); 1 is plain ML-EM."""
    eval_every: int = 5
    """Hand the volumes to the engine for scoring every this many iterations."""
    psf_sigma_px: float = 0.0
    """Gaussian PSF of the forward model with ``psf = "fixed"``, σ in EI px (0: none)."""
    psf: str = "fixed"
    """PSF of the forward model: "fixed" (psf_sigma_px), "focus" or "model" (the dataset's PSF model)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.psf_sigma_px) and self.psf_sigma_px >= 0):
            raise ParameterError(f"psf_sigma_px must be a finite number ≥ 0 px, not {self.psf_sigma_px}")
        if self.psf not in PSF_CHOICES:
            raise ParameterError(f"psf must be one of {', '.join(PSF_CHOICES)}, not {self.psf!r}")


class RLD(ClassicalMethod):
    name = "rld"
    description = "Richardson-Lucy / ML-EM over all views, optional (depth-dependent) Gaussian PSF"
    Params = RLDParams
    profiles = {"quick": {}, "paper": {}}

    @property
    def psf_sigma_px(self) -> float:
        return self.params.psf_sigma_px

    def projector(self, problem: Problem) -> ShiftAddProjector:
        """The projector, with the dataset's PSF model (``psf = "focus"`` or ``"model"``) in A."""
        fixed = super().projector(problem)
        if self.params.psf == "fixed":
            return fixed
        sigma = psf_sigma_px(problem.meta.get("psf"), problem.geometry, fixed.grid.axis_um("z"),
                             focus_only=self.params.psf == "focus")
        return ShiftAddProjector(problem.geometry, fixed.shape[0], bounds_um=problem.eval_grid.bounds_um,
                                 psf_sigma_px=sigma)

    def start(self, projector: ShiftAddProjector, images: np.ndarray, keep: np.ndarray | None
              ) -> tuple[np.ndarray, dict]:
        volume = np.where(projector.ones_adjoint > 0, uniform_level(projector, images, keep), 0).astype(np.float32)
        # Held-out pixels leave the likelihood: ratio 0 there, sensitivity Aᵀ·keep.
        sensitivity = projector.ones_adjoint if keep is None else projector.adjoint(keep)
        buffer = np.empty(projector.shape, dtype=np.float32)
        return volume, {"inv_sensitivity": reciprocal(sensitivity), "buffer": buffer, "keep": keep}

    def iterate(self, projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray, state: dict) -> np.ndarray:
        estimate = projector.forward(volume)
        ratio = np.divide(images, estimate, out=np.zeros_like(estimate), where=estimate > 0)
        if state["keep"] is not None:
            ratio *= state["keep"]
        back = projector.adjoint(ratio, out=state["buffer"])
        lam = np.float32(self.params.relaxation)
        multiplicative_update(volume.reshape(-1), back.reshape(-1), state["inv_sensitivity"].reshape(-1), lam)
        return volume
