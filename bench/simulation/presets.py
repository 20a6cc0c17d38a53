"""Imaging presets: named sets of renderer, contrast, camera, optics, calibration and tag physics.

A dataset's ``preset`` fills every imaging field left at None
(``--set poiseuille.preset=lab --set poiseuille.photons_peak=100`` keeps
lab's values except the photon budget). The values and their sources are
in docs/imaging.md:

* ``ideal``: exact line integrals, no noise, no blur, exact calibration;
* ``thesis``: the thesis' Monte Carlo splatting (convergence stop at 0.5 %) and its image smoothing
  (Appendix 1 names ``gaussian_filter`` without a σ; 1 px assumed, docs/imaging.md), nothing else;
* ``lab``: photobleached contrast (dark tags on the Rhodamine 6G background),
  a scientific CMOS camera with 10⁴ photons per pixel of dye fluorescence and
  5 % stray light, the FIMic PSF, 0.35 px calibration error (thesis: volume
  self-calibration) and Rhodamine 6G diffusion;
* ``low_light``: ``lab`` with 300 photons per pixel of dye fluorescence.

The plug-ins' default preset is ``ideal`` (SynthesisParams.preset); the command line's is ``lab``
(:data:`COMMAND_LINE_PRESET`, ``--imaging``; docs/imaging.md and docs/decisions.md say why).
"""

from __future__ import annotations

import math
from typing import Any

from bench.simulation.camera import Camera
from bench.core.errors import ParameterError

# Rhodamine 6G in water at 25 °C, 4.14e-10 m²/s (Gendron et al., J. Fluoresc. 18, 2008), in µm²/s.
RHODAMINE_6G_DIFFUSION_UM2_S = 414.0
# The thesis smooths its synthetic images (Appendix 1: scipy.ndimage.gaussian_filter) without giving σ;
# 1 full-resolution px is assumed (docs/imaging.md: what it changes, measured).
THESIS_SMOOTHING_PX = 1.0

PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {"renderer": "exact", "contrast": "bright", "camera": False, "photons_peak": 1.0e4,
              "background_fraction": 0.0, "blur_sigma_px": 0.0, "optics": "none", "calibration_error_px": 0.0,
              "diffusion_um2_s": 0.0},
    "thesis": {"renderer": "montecarlo", "contrast": "bright", "camera": False, "photons_peak": 1.0e4,
               "background_fraction": 0.0, "blur_sigma_px": THESIS_SMOOTHING_PX, "optics": "none",
               "calibration_error_px": 0.0, "diffusion_um2_s": 0.0},
    "lab": {"renderer": "exact", "contrast": "bleached", "camera": True, "photons_peak": 1.0e4,
            "background_fraction": 0.05, "blur_sigma_px": 0.0, "optics": "fimic", "calibration_error_px": 0.35,
            "diffusion_um2_s": RHODAMINE_6G_DIFFUSION_UM2_S},
    "low_light": {"renderer": "exact", "contrast": "bleached", "camera": True, "photons_peak": 300.0,
                  "background_fraction": 0.05, "blur_sigma_px": 0.0, "optics": "fimic", "calibration_error_px": 0.35,
                  "diffusion_um2_s": RHODAMINE_6G_DIFFUSION_UM2_S},
}
PRESET_FIELDS = tuple(PRESETS["ideal"])
CAMERA_FIELDS = ("photons_peak", "reference_frames", "quantum_efficiency", "read_noise_e", "dark_offset_counts",
                 "gain_counts_per_e", "bit_depth", "full_well_e")
"""Parameters that only the camera model reads (docs/imaging.md): refused while the camera is off."""
COMMAND_LINE_PRESET = "lab"
"""The imaging of ``run``, ``sweep`` and ``datasets build`` unless ``--imaging`` (or a dataset's own
``--set NAME.preset=``) says otherwise: a verdict is about the conditions users record under. The
plug-ins' own default (Python API) stays ``ideal``, the reference without any assumed camera."""
CHOICES = {"renderer": ("exact", "montecarlo"), "contrast": ("bright", "bleached"), "optics": ("none", "fimic")}


def check_preset(name: str) -> str:
    """``name`` if it is a preset, else a :class:`ParameterError` listing them."""
    if name not in PRESETS:
        raise ParameterError(f"unknown imaging preset {name!r}; choose one of {', '.join(PRESETS)}")
    return name


def with_preset(cls: type, overrides: dict[str, Any], preset: str | None) -> dict[str, Any]:
    """``overrides`` of dataset plug-in ``cls`` with ``preset`` added where the dataset has imaging
    (a ``preset`` field) and the overrides do not choose one; unchanged for ``preset`` None."""
    has_imaging = "preset" in getattr(cls.Params, "__dataclass_fields__", {})
    if preset is None or not has_imaging or "preset" in overrides:
        return overrides
    return {"preset": check_preset(preset), **overrides}


def apply_preset(params: Any) -> None:
    """Fill the imaging fields of ``params`` (a frozen SynthesisParams) left at None from its preset; validate."""
    check_preset(params.preset)
    for name, value in PRESETS[params.preset].items():
        if getattr(params, name) is None:
            object.__setattr__(params, name, value)
    if not params.camera:
        _check_camera_off(params)
    for name, choices in CHOICES.items():
        if getattr(params, name) not in choices:
            raise ParameterError(f"{name} must be one of {', '.join(choices)}, not {getattr(params, name)!r}")
    _non_negative(params, "background_fraction", "(stray light per photons_peak)")
    _non_negative(params, "blur_sigma_px", "px (Gaussian smoothing of the images)")
    _non_negative(params, "calibration_error_px", "px (RMS offset error)")
    _non_negative(params, "calibration_tilt_error", "(RMS slope error)")
    _non_negative(params, "diffusion_um2_s", "µm²/s")
    if not (math.isfinite(params.photons_peak) and params.photons_peak > 0):
        raise ParameterError(f"photons_peak must be a finite number > 0 photons per pixel, not {params.photons_peak}")
    if not (math.isfinite(params.bleach_depth) and 0 < params.bleach_depth <= 1):
        raise ParameterError(f"bleach_depth must lie in (0, 1] (bleached fraction of the dye at a beamlet's "
                             f"peak), not {params.bleach_depth}")
    if not (math.isfinite(params.signal_ratio_t1) and params.signal_ratio_t1 > 0):
        raise ParameterError(f"signal_ratio_t1 must be a finite number > 0 (tag intensity at t1 over t0), "
                             f"not {params.signal_ratio_t1}")
    if params.reference_frames < 1:
        raise ParameterError(f"reference_frames must be ≥ 1, not {params.reference_frames}")
    if not (math.isfinite(params.slab_um) and params.slab_um > 0):
        raise ParameterError(f"slab_um must be a finite thickness > 0 µm, not {params.slab_um}")
    check_cross_nodes(params.cross_nodes)
    if params.renderer == "montecarlo" and params.optics != "none":
        raise ParameterError("the montecarlo renderer has no optics model: set optics=none or renderer=exact")
    camera(params)


def _check_camera_off(params: Any) -> None:
    """A :class:`ParameterError` when camera parameters differ from the preset's (or their defaults) while the
    camera is off: the images (noise-free, scaled to 16 bits) would not change, only the dataset's key."""
    fields = params.__dataclass_fields__
    preset = PRESETS[params.preset]
    changed = [name for name in CAMERA_FIELDS
               if getattr(params, name) != (preset[name] if name in PRESET_FIELDS else fields[name].default)]
    if changed:
        raise ParameterError(f"{', '.join(changed)}: camera parameter(s) with the camera off (preset "
                             f"{params.preset}, camera={params.camera}) change nothing in the images; drop them "
                             f"or set camera=true (or a preset with a camera: lab, low_light)")


def check_cross_nodes(cross_nodes: int) -> None:
    """The exact renderer's cross-section split: 1 piece, or a lattice of 7-15 pieces per axis."""
    if cross_nodes != 1 and not 7 <= cross_nodes <= 15:
        raise ParameterError(f"cross_nodes must be 1 or 7-15 lattice pieces per axis, not {cross_nodes}")


def camera(params: Any) -> Camera:
    """The camera of a dataset's parameters (validated)."""
    return Camera(quantum_efficiency=params.quantum_efficiency, read_noise_e=params.read_noise_e,
                  dark_offset_counts=params.dark_offset_counts, gain_counts_per_e=params.gain_counts_per_e,
                  bit_depth=params.bit_depth, full_well_e=params.full_well_e)


def _non_negative(params: Any, name: str, unit: str) -> None:
    value = getattr(params, name)
    if not (math.isfinite(value) and value >= 0):
        raise ParameterError(f"{name} must be a finite number ≥ 0 {unit}, not {value}")
