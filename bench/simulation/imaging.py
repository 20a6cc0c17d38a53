"""The imaging chain of a synthetic dataset: clean images, photons, camera counts, calibration error.

For each instant the tags (:func:`bench.simulation.tags.tagged`) are rendered clean
in µm of line integral (``renderer``: :func:`bench.simulation.render_exact.render_exact`
or the Monte Carlo :func:`bench.simulation.synthesis.render_instant`), pasted on the
sensor at the true calibration (the field stop keeps each EI's light in
its EI), turned into photons per pixel (``contrast``), exposed by the
camera and cut into EIs with the calibration handed to the methods, which
may differ from the true one by a random per-view error
(:func:`perturbed_calibration`). Everything is in docs/imaging.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from bench.simulation.beamlets import BeamletArray
from bench.core.errors import DatasetError
from bench.core.geometry import FIMicGeometry
from bench.core.optics import FIMicOptics
from bench.simulation.presets import camera
from bench.simulation.render_exact import paste, render_exact
from bench.simulation.synthesis import Rendering, SynthesisParams, render_instant
from bench.simulation.tags import tagged

UINT16_MAX = 65535


def tag_state(params: SynthesisParams, beamlets: BeamletArray, times_s: tuple[float, ...],
              instant: int) -> tuple[BeamletArray, float]:
    """The beamlets (widened by diffusion) and their amplitude at ``times_s[instant]``."""
    t1 = times_s[1] if len(times_s) > 1 else 0.0
    return tagged(beamlets, times_s[instant], diffusion_um2_s=params.diffusion_um2_s,
                  signal_ratio_t1=params.signal_ratio_t1, t1_s=t1)


def optics(params: SynthesisParams) -> FIMicOptics | None:
    """The PSF model of ``params.optics`` (None: no blur)."""
    return FIMicOptics(focus_z_um=params.focus_z_um) if params.optics == "fimic" else None


def psf_meta(params: SynthesisParams) -> dict[str, Any]:
    """meta.json's ``psf`` entry: what a PSF-aware method may read."""
    model = optics(params)
    return model.to_meta() if model is not None else {"model": "none"}


def render_clean(params: SynthesisParams, beamlets: BeamletArray, amplitude: float, geometry: FIMicGeometry, *,
                 transport: Callable[[np.ndarray], np.ndarray] | None, progress: bool, label: str) -> Rendering:
    """Clean images (µm of line integral) of one instant by ``params.renderer``."""
    if params.renderer == "montecarlo":
        rendering = render_instant(beamlets, geometry, params=params, transport=transport, progress=progress,
                                   label=label)
        rendering.views *= amplitude
        rendering.sensor = paste(rendering.views, geometry)
        return rendering
    return render_exact(beamlets, geometry, slab_um=params.slab_um, cross_nodes=params.cross_nodes,
                        amplitude=amplitude, transport=transport, optics=optics(params),
                        blur_sigma_px=params.blur_sigma_px)


def perturbed_calibration(geometry: FIMicGeometry, *, offset_rms_px: float, tilt_rms: float, seed: int,
                          depth_um: float) -> tuple[FIMicGeometry, dict[str, float]]:
    """``geometry`` with random per-view errors of the used lenses, and the realised RMS figures.

    Offsets (b_x, b_y) get a random 2-D error scaled so that √mean(δb_x² + δb_y²)
    over the used views is exactly ``offset_rms_px`` (px, full resolution);
    slopes (a_x, a_y) likewise ``tilt_rms``. ``reprojection_rms_px`` is the
    RMS image displacement over the views and depths uniform in ±depth/2.
    """
    rng = np.random.default_rng([seed, 11])
    used = [i for i, v in enumerate(geometry.views) if v.used]

    def errors(rms: float) -> np.ndarray:
        draw = rng.standard_normal((len(used), 2))
        return draw * (rms / math.sqrt(np.mean(np.sum(draw**2, axis=1)))) if rms > 0 else np.zeros_like(draw)

    db, da = errors(offset_rms_px), errors(tilt_rms)
    views = list(geometry.views)
    for i, (bx, by), (ax, ay) in zip(used, db, da):
        v = views[i]
        views[i] = replace(v, b_x=v.b_x + bx, b_y=v.b_y + by, a_x=v.a_x + ax, a_y=v.a_y + ay)
    k = geometry.px_per_um
    # mean over z uniform in ±D/2 of |δb + k·δa·z|² = |δb|² + k²|δa|²·D²/12 (the cross term averages out)
    reprojection = math.sqrt(np.mean(np.sum(db**2, axis=1) + k * k * np.sum(da**2, axis=1) * depth_um**2 / 12))
    return replace(geometry, views=tuple(views)), {
        "offset_rms_px": float(math.sqrt(np.mean(np.sum(db**2, axis=1)))),
        "tilt_rms": float(math.sqrt(np.mean(np.sum(da**2, axis=1)))),
        "reprojection_rms_px": float(reprojection),
        "seed": seed,
    }


@dataclass(frozen=True)
class Recording:
    """What the camera wrote: counts (uint16) per instant, the reference EIs, and how to read them back."""

    sensors: list[np.ndarray]
    views: list[np.ndarray]
    reference: np.ndarray | None
    meta: dict[str, Any]


def record(renderings: list[Rendering], methods_geometry: FIMicGeometry, params: SynthesisParams,
           dye_depth_um: float) -> Recording:
    """Photons, camera counts and EIs of the clean renderings (their sensors, at the true calibration).

    Bright tags: photons = photons_peak·(T/max T + f); bleached:
    photons = photons_peak·(1 − β·T/L + f) with f = ``background_fraction`` and L = ``dye_depth_um``
    (the tagged depth, filled with dye). Noise streams are seeded by
    (``params.seed``, instant), independent of the rendering's.
    """
    clean = [r.sensor for r in renderings]
    peak = max(float(s.max()) for s in clean)
    if not peak > 0:
        raise DatasetError("no beamlet light reached the sensor; check the beamlets and the calibration")
    bleached = params.contrast == "bleached"
    stray = params.photons_peak * params.background_fraction
    if bleached:
        photons = [np.maximum(params.photons_peak * (1 - params.bleach_depth * s / dye_depth_um), 0)
                   + stray for s in clean]
        per_um = params.photons_peak * params.bleach_depth / dye_depth_um  # photons per µm of tag
    else:
        photons = [params.photons_peak * s / peak + stray for s in clean]
        per_um = params.photons_peak / peak
    untagged = params.photons_peak + stray
    sensor_camera = camera(params) if params.camera else None
    if sensor_camera is None:
        brightest = max([float(p.max()) for p in photons] + ([untagged] if bleached else []))
        gain = UINT16_MAX / brightest
        sensors = [np.clip(np.rint(p * gain), 0, UINT16_MAX).astype(np.uint16) for p in photons]
        camera_meta: dict[str, Any] = {"model": "none", "dark_offset_counts": 0.0, "counts_per_photon": gain}
    else:
        gain = sensor_camera.counts_per_photon
        sensors = [sensor_camera.expose(p, np.random.default_rng([params.seed, 7, i])) for i, p in enumerate(photons)]
        camera_meta = sensor_camera.to_meta()
    views = [np.stack([methods_geometry.crop(s, v) for v in methods_geometry.used_views]) for s in sensors]
    reference = None
    if bleached:
        shape = views[0].shape
        if sensor_camera is None:
            reference = np.full(shape, np.rint(untagged * gain), dtype=np.uint16)
        else:
            rng = np.random.default_rng([params.seed, 7, len(sensors)])
            frames = [sensor_camera.expose(np.full(shape, untagged), rng) for _ in range(params.reference_frames)]
            reference = np.rint(np.mean(frames, axis=0)).astype(np.uint16)
    saturation = sensor_camera.saturation_counts if sensor_camera is not None else UINT16_MAX
    meta = {
        "contrast": params.contrast,
        "camera": camera_meta,
        "intensity_scale": gain * per_um,
        "intensity_unit": ("counts above the dark offset per µm of tag line integral (bright tags); "
                           "bleached tags: counts of dip per µm"),
        "bleached_scale_um": dye_depth_um * untagged / (params.bleach_depth * params.photons_peak)
        if bleached else None,
        "preprocess": {"background": ("reference" if bleached else "fit") if params.camera or bleached
                       else "none"},
        "reference": "reference_views.tif" if bleached else None,
        "saturated_fraction": [float(np.mean(s >= saturation)) for s in sensors],
        "photons_per_um": per_um,
    }
    return Recording(sensors, views, reference, meta)
