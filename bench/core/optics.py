"""Depth-dependent blur of every FIMic view: a Gaussian PSF derived from thesis Table 2.1.

Each microlens of pitch p images the objective's back focal plane (BFP)
through a sub-aperture: the relay maps the BFP onto the MLA at
f_RL/f_TL = 0.5, so a lens covers a disc of diameter p·f_TL/f_RL = 2 mm of
the 11.2 mm aperture stop, and its numerical aperture is

    NA_view = (p·f_TL/f_RL) / (2·f_MO) = 0.05   (objective: AS/(2 f_MO) = 0.28).

In focus a view's PSF is the Airy pattern of that sub-aperture, whose
Gaussian fit has σ₀ = 0.21·λ/NA_view (Zhang et al. 2007) = 2.33 µm at the
Rhodamine 6G emission (λ = 0.555 µm). Away from the focal plane z_f a
point is spread over the sub-aperture's cone of rays: with ray slopes
a = d/d_z for direction cosines d uniform on a disc of radius NA_view
(variance NA_view²/4 per axis), a point at depth z lands at k·(x + a·z),
so its geometric blur has the covariance (z − z_f)²·(NA_view²/4)·J·Jᵀ in
object space, J = ∂a/∂d = I/d_z + d·dᵀ/d_z³ the slope Jacobian at the
view's direction (J = I on axis; 6 % wider radially for the outer views).
The PSF is the Gaussian of covariance σ₀²·I + that term: its width grows
linearly, σ ≈ NA_view·|z − z_f|/2 = 0.025·|z − z_f|, once |z − z_f| ≫ 2σ₀/NA_view
(93 µm). The derivation is in docs/imaging.md.

References
----------
B. Zhang, J. Zerubia and J.-C. Olivo-Marin, "Gaussian approximations of
fluorescence microscope point-spread function models", Appl. Opt. 46 (2007).
G. Scrofani et al., "FIMic: design for ultimate 3D-integral microscopy of
in-vivo biological samples", Biomed. Opt. Express 9 (2018).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bench.core import geometry as g
from bench.core.errors import DatasetError, ParameterError
from bench.core.geometry import FIMicGeometry, View

# Gaussian fit of the in-focus Airy pattern: σ = 0.21 λ/NA (Zhang et al. 2007, paraxial widefield).
AIRY_SIGMA_FACTOR = 0.21
RHODAMINE_6G_EMISSION_UM = 0.555  # emission maximum of Rhodamine 6G in water, ≈ 550-560 nm
PSF_MODEL = "fimic-gaussian"


@dataclass(frozen=True)
class FIMicOptics:
    """The imaging optics of thesis Table 2.1 (lengths in mm) and the focal plane of the views."""

    f_mo_mm: float = g.F_MO_MM
    aperture_stop_mm: float = g.APERTURE_STOP_MM
    f_tl_mm: float = g.F_TL_MM
    f_rl_mm: float = g.F_RL_MM
    mla_pitch_mm: float = g.MLA_PITCH_MM
    wavelength_um: float = RHODAMINE_6G_EMISSION_UM
    focus_z_um: float = 0.0  # the views' focal plane: the centre of the measurement box

    def __post_init__(self) -> None:
        values = (self.f_mo_mm, self.aperture_stop_mm, self.f_tl_mm, self.f_rl_mm, self.mla_pitch_mm,
                  self.wavelength_um)
        if not all(math.isfinite(v) and v > 0 for v in values) or not math.isfinite(self.focus_z_um):
            raise ParameterError("optics need finite, positive focal lengths, pitch and wavelength "
                                 "and a finite focus_z_um")
        if self.subaperture_mm > self.aperture_stop_mm:
            raise ParameterError(f"a microlens sub-aperture of {self.subaperture_mm:g} mm exceeds the "
                                 f"{self.aperture_stop_mm:g} mm aperture stop: check the focal lengths")

    @property
    def na_objective(self) -> float:
        """Numerical aperture of the objective, AS/(2 f_MO) (0.28)."""
        return self.aperture_stop_mm / (2 * self.f_mo_mm)

    @property
    def subaperture_mm(self) -> float:
        """Diameter of the BFP disc one microlens covers, p·f_TL/f_RL (2 mm)."""
        return self.mla_pitch_mm * self.f_tl_mm / self.f_rl_mm

    @property
    def na_view(self) -> float:
        """Numerical aperture of one view, sub-aperture/(2 f_MO) (0.05)."""
        return self.subaperture_mm / (2 * self.f_mo_mm)

    @property
    def sigma_focus_um(self) -> float:
        """σ of a view's in-focus PSF in object space, 0.21·λ/NA_view, µm (2.33)."""
        return AIRY_SIGMA_FACTOR * self.wavelength_um / self.na_view

    @property
    def depth_of_field_um(self) -> float:
        """Full depth over which the PSF stays within √2 of its focus width, 4σ₀/NA_view, µm (186)."""
        return 4 * self.sigma_focus_um / self.na_view

    def covariance_um2(self, view: View, z_um: np.ndarray) -> np.ndarray:
        """PSF covariance (..., 2, 2) in object space (x, y), µm², of ``view`` at depths ``z_um``."""
        a = np.array([view.a_x, view.a_y])
        d = a / math.sqrt(1.0 + a @ a)  # direction cosines of the view
        dz = math.sqrt(1.0 - d @ d)
        jac = np.eye(2) / dz + np.outer(d, d) / dz**3
        slope = (self.na_view**2 / 4) * (jac @ jac.T)
        defocus = (np.asarray(z_um, dtype=np.float64) - self.focus_z_um) ** 2
        return self.sigma_focus_um**2 * np.eye(2) + defocus[..., None, None] * slope

    def sigma_um(self, view: View, z_um: np.ndarray) -> np.ndarray:
        """Isotropic equivalent σ = √(trace Σ / 2) of ``view``'s PSF at depths ``z_um``, µm."""
        cov = self.covariance_um2(view, z_um)
        return np.sqrt((cov[..., 0, 0] + cov[..., 1, 1]) / 2)

    def to_meta(self) -> dict[str, Any]:
        """The model as meta.json's ``psf`` entry (what methods may read)."""
        return {"model": PSF_MODEL, **asdict(self), "na_view": self.na_view, "sigma_focus_um": self.sigma_focus_um}


def from_meta(psf: dict[str, Any] | None) -> FIMicOptics | None:
    """The optics of a ``meta["psf"]`` entry; None for a dataset without blur (``model = "none"``)."""
    if not psf or psf.get("model") == "none":
        return None
    if psf.get("model") != PSF_MODEL:
        raise DatasetError(f"unknown PSF model {psf.get('model')!r} in meta.json; expected {PSF_MODEL!r} or 'none'")
    fields = FIMicOptics.__dataclass_fields__
    return FIMicOptics(**{k: v for k, v in psf.items() if k in fields})


def psf_sigma_px(psf: dict[str, Any] | None, geometry: FIMicGeometry, z_um: np.ndarray, *,
                 focus_only: bool = False) -> np.ndarray:
    """σ (n_views, nz) in the geometry's (binned) pixels of every used view at depths ``z_um``.

    ``focus_only`` gives the in-focus σ at every depth (the PSF model's
    "σ at focus"); a dataset without blur gives zeros.
    """
    z_um = np.asarray(z_um, dtype=np.float64)
    optics = from_meta(psf)
    shape = (len(geometry.used_views), len(z_um))
    if optics is None:
        return np.zeros(shape)
    if focus_only:
        return np.full(shape, optics.sigma_focus_um * geometry.px_per_um)
    return np.stack([optics.sigma_um(view, z_um) for view in geometry.used_views]) * geometry.px_per_um
