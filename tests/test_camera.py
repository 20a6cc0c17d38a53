"""The camera and the imaging chain of a dataset: noise statistics, presets, calibration error, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.simulation.camera import Camera
from bench.simulation.beamlets import BeamletArray
from bench.core.errors import ParameterError
from bench.core.geometry import FIMicGeometry
from bench.store.preprocess import background_fit, tag_images
from bench.simulation.presets import PRESET_FIELDS, PRESETS
from bench.core.registry import default_registry
from bench.simulation.render_exact import render_exact

PIXELS = 1_000_000


@pytest.mark.parametrize("photons", [0.0, 3.0, 200.0, 5000.0])
@pytest.mark.parametrize("read_noise_e", [1.4, 6.0])
def test_counts_follow_poisson_plus_read_noise(photons, read_noise_e):
    """Mean and variance of many pixels match offset + g·QE·λ and g²(QE·λ + σ_r²) + 1/12 within 3σ."""
    camera = Camera(read_noise_e=read_noise_e)
    counts = camera.expose(np.full(PIXELS, photons), np.random.default_rng(1)).astype(np.float64)
    mean, var = camera.mean_counts(photons), camera.variance_counts(photons)
    g, electrons = camera.gain_counts_per_e, camera.quantum_efficiency * photons
    assert abs(counts.mean() - mean) < 3 * math.sqrt(var / PIXELS)
    # Var(s²) ≈ (κ₄ + 2σ⁴)/N; κ₄ of the Poisson part is g⁴·QE·λ (Gaussian read noise has none).
    assert abs(counts.var() - var) < 3 * math.sqrt((g**4 * electrons + 2 * var**2) / PIXELS)


def test_a_dark_noiseless_frame_is_the_offset():
    counts = Camera(read_noise_e=0.0).expose(np.zeros(100), np.random.default_rng(0))
    assert np.all(counts == 100)


def test_full_well_and_bit_depth_saturate_and_electrons_invert_the_gain():
    camera = Camera(bit_depth=12)
    assert camera.saturation_counts == 4095 and camera.max_counts == 4095
    assert np.all(camera.expose(np.full(1000, 1e7), np.random.default_rng(0)) == 4095)
    deep = Camera(full_well_e=1000.0, read_noise_e=0.0)
    assert np.all(deep.expose(np.full(1000, 1e6), np.random.default_rng(0)) == round(100 + 2.17 * 1000))
    np.testing.assert_allclose(camera.electrons(camera.mean_counts(np.array([0.0, 50.0]))), [0.0, 41.0], rtol=1e-6)


@pytest.mark.parametrize("bad", [
    {"quantum_efficiency": 0.0}, {"quantum_efficiency": 1.2}, {"read_noise_e": -1.0}, {"read_noise_e": math.inf},
    {"gain_counts_per_e": 0.0}, {"bit_depth": 7}, {"bit_depth": 17}, {"full_well_e": math.nan},
    {"dark_offset_counts": 300.0, "bit_depth": 8}, {"dark_offset_counts": -1.0},
])
def test_bad_camera_is_one_clear_error(bad):
    with pytest.raises(ParameterError) as info:
        Camera(**bad)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("key, value", [
    ("photons_peak", "-5"), ("photons_peak", "nan"), ("photons_peak", "inf"), ("photons_peak", "0"),
    ("background_fraction", "-1"), ("read_noise_e", "nan"), ("calibration_error_px", "-0.1"),
    ("calibration_error_px", "inf"), ("calibration_tilt_error", "nan"), ("bit_depth", "20"),
    ("diffusion_um2_s", "-1"), ("preset", "studio"), ("contrast", "grey"), ("renderer", "raytrace"),
    ("dark_offset_counts", "70000"), ("bleach_depth", "1.5"), ("cross_nodes", "4"),
])
def test_bad_imaging_parameter_is_one_clear_error(key, value):
    plugin = default_registry().get("datasets", "poiseuille")
    with pytest.raises(ParameterError) as info:
        plugin.make_params("quick", {key: value})
    assert "\n" not in str(info.value)


def test_presets_fill_unset_fields_and_overrides_win():
    plugin = default_registry().get("datasets", "poiseuille")
    lab = plugin.make_params("quick", {"preset": "lab", "photons_peak": "100"})
    assert lab.contrast == "bleached" and lab.camera and lab.calibration_error_px == 0.35
    assert lab.photons_peak == 100.0 and lab.diffusion_um2_s == pytest.approx(414.0)
    for name, values in PRESETS.items():
        params = plugin.make_params("quick", {"preset": name})
        assert {k: getattr(params, k) for k in PRESET_FIELDS} == values
    with pytest.raises(ParameterError, match="montecarlo renderer has no optics"):
        plugin.make_params("quick", {"preset": "thesis", "optics": "fimic"})
    assert plugin.make_params("quick", {"preset": "thesis", "blur_sigma_px": "0"}).blur_sigma_px == 0.0
    with pytest.raises(ParameterError, match="blur_sigma_px must be a finite number ≥ 0 px"):
        plugin.make_params("quick", {"preset": "thesis", "blur_sigma_px": "-1"})


def test_background_fit_ignores_the_tags():
    """A sigma-clipped surface under dark (or bright) spots recovers the smooth background."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:200, 0:200] / 200.0
    background = 1000 + 80 * x - 50 * y + 40 * x * y
    spots = np.zeros_like(background)
    spots[40:70, 50:150] = 300.0
    spots[120:180, 20:60] = 200.0
    for sign in (-1, 1):
        image = background + sign * spots + rng.normal(0, 10, background.shape)
        fit = background_fit(image, dark_tags=sign < 0)
        assert np.abs(fit - background).max() < 3.0  # 0.3 of the noise, 1 % of the spots


def test_bleached_tags_are_the_relative_dip_times_the_scale():
    meta = {"camera": {"dark_offset_counts": 100.0}, "contrast": "bleached", "preprocess": {"background": "reference"},
            "bleached_scale_um": 2000.0, "intensity_scale": 1.0}
    reference = np.full((2, 8, 8), 1100, dtype=np.uint16)
    frame = reference.copy()
    frame[0, 2, 3] = 600  # half the background
    frame[1, 5, 5] = 1200  # above it: clipped to no tag
    tags = tag_images(frame, meta, reference)
    assert tags[0, 2, 3] == pytest.approx(1000.0) and tags[1, 5, 5] == 0 and tags.sum() == pytest.approx(1000.0)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    overrides = {"grid": 24, "preset": "lab", "calibration_error_px": 1.0, "calibration_tilt_error": 2e-4}
    path = dataset_store.ensure_dataset("poiseuille", root=root, overrides=overrides, progress=False)
    return path, json.loads((path / "meta.json").read_text())


def test_lab_entry_stores_counts_reference_and_both_calibrations(lab):
    path, meta = lab
    assert {"calibration_true.csv", "reference_views.tif", "views_t1.tif"} <= set(meta["files"])
    assert "convergence.csv" not in meta["files"]  # no Monte Carlo
    assert meta["contrast"] == "bleached" and meta["camera"]["model"] == "camera"
    assert meta["psf"]["model"] == "fimic-gaussian" and meta["psf"]["na_view"] == pytest.approx(0.05)
    error = meta["calibration_error"]
    assert error["offset_rms_px"] == pytest.approx(1.0) and error["tilt_rms"] == pytest.approx(2e-4)
    k, depth = FIMicGeometry.default().px_per_um, 1800.0
    assert error["reprojection_rms_px"] == pytest.approx(math.sqrt(1.0 + (k * 2e-4 * depth) ** 2 / 12), rel=1e-9)
    problem = loading.load_problem(path)
    assert "psf" in problem.meta and "calibration_error" not in problem.meta
    assert problem.images.min() >= 0 and np.isfinite(problem.images).all()


@pytest.fixture(scope="module")
def miscalibrated(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    overrides = {"grid": 16, "preset": "ideal", "calibration_error_px": 1.0, "times_s": "0"}
    return dataset_store.ensure_dataset("poiseuille", root=root, overrides=overrides, progress=False)


def test_calibration_error_is_in_the_images_not_in_the_methods_calibration(miscalibrated):
    """The images follow calibration_true.csv; calibration.csv, handed to the methods, is off by the stated RMS."""
    path = miscalibrated
    true = FIMicGeometry.from_csv(path / "calibration_true.csv")
    methods = FIMicGeometry.from_csv(path / "calibration.csv")
    assert true.views == FIMicGeometry.default().views
    used = [(a, b) for a, b in zip(true.views, methods.views) if a.used]
    offsets = np.array([(b.b_x - a.b_x, b.b_y - a.b_y) for a, b in used])
    assert math.sqrt(np.mean(np.sum(offsets**2, axis=1))) == pytest.approx(1.0)
    assert all(a == b for a, b in zip(true.views, methods.views) if not a.used)
    problem = loading.load_problem(path)
    assert problem.geometry.views == methods.views
    beamlets = BeamletArray.grid()
    rendered_true = render_exact(beamlets, true)
    recorded = np.stack([methods.crop(rendered_true.sensor, v) for v in methods.used_views])
    rounding = 0.5 / problem.meta["intensity_scale"]
    assert np.abs(problem.images[0] - recorded).max() <= rounding + 1e-3  # 16-bit rounding, float32
    assert np.abs(problem.images[0] - render_exact(beamlets, methods).views).max() > 100 * rounding
