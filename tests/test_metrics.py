"""Metrics against scikit-image, FWHM against the analytic Gaussian, normalisation options."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import gaussian_filter1d
from skimage.metrics import (
    mean_squared_error,
    normalized_root_mse,
    peak_signal_noise_ratio,
    structural_similarity,
)

from bench.errors import ParameterError
from bench.geometry import FIMicGeometry
from bench.normalise import least_squares_gain, normalise_pair
from bench.problem import Beamlet, EvalGrid, Problem
from bench.profiles import central_beamlet, half_maximum_width, line_profile_x, peak_height, profile_fwhm

ROOT = Path(__file__).resolve().parent.parent
SIGMA_PER_FWHM = 1 / (2 * math.sqrt(2 * math.log(2)))  # σ = FWHM / 2.3548


def load_metric(name: str):
    """The metric class of ``metrics/<name>.py``, imported as the registry does."""
    module_name = f"bench._plugins.metrics.test_{name}"
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "metrics" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return next(v for v in vars(module).values() if getattr(v, "name", None) == name and isinstance(v, type))


def beamlet_volume(grid: EvalGrid, beamlets: tuple[Beamlet, ...], shift_x_um: float = 0.0) -> np.ndarray:
    """Gaussian beamlets along z (FWHM in x and y as declared), shifted by ``shift_x_um``."""
    points = grid.points_um()
    volume = np.zeros(grid.shape, dtype=np.float64)
    for b in beamlets:
        sigma = b.fwhm_um * SIGMA_PER_FWHM
        r2 = (points[..., 0] - b.x_um - shift_x_um) ** 2 + (points[..., 1] - b.y_um) ** 2
        volume += np.exp(-r2 / (2 * sigma**2))
    return volume.astype(np.float32)


def make_problem(grid: EvalGrid, truth: np.ndarray, beamlets: tuple[Beamlet, ...]) -> Problem:
    geometry = FIMicGeometry.default().binned(8)
    n = len(geometry.view_numbers)
    images = np.zeros((truth.shape[0], n, geometry.ei_size_px, geometry.ei_size_px), np.float32)
    return Problem("test", geometry, images, np.arange(truth.shape[0]) * 0.1, grid, truth, beamlets)


# DESIGN.md §3: 3 × 2 beamlets, 500 µm apart, FWHM 90 µm.
BEAMLETS = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray]:
    """A beamlet truth and a blurred, scaled, offset, noisy reconstruction of it (24 × 20 × 28)."""
    grid = EvalGrid((24, 20, 28))
    truth = beamlet_volume(grid, BEAMLETS)
    rng = np.random.default_rng(0)
    recon = 3.0 * gaussian_filter1d(truth, 1.0, axis=2) + 0.2 + 0.05 * rng.standard_normal(truth.shape)
    return recon.astype(np.float32), truth


@pytest.mark.parametrize("normalisation", ["percentile", "minmax", "lsq_gain"])
def test_ssim_psnr_nrmse_mse_equal_scikit_image(pair, normalisation):
    recon, truth = pair
    v32, t32 = normalise_pair(recon, truth, normalisation)
    # SSIM runs in float32 (memory at 256³); PSNR/NRMSE/MSE accumulate in float64.
    v, t = v32.astype(np.float64), t32.astype(np.float64)
    kw = {"problem": None, "instant": 0}
    params = {"normalisation": normalisation}

    def value(name: str) -> dict[str, float]:
        cls = load_metric(name)
        return cls(cls.make_params("paper", params)).compute(recon, truth, **kw)

    expected_ssim = structural_similarity(
        t32, v32, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    assert value("ssim")["ssim"] == pytest.approx(expected_ssim, rel=1e-12)
    assert value("psnr")["psnr_db"] == pytest.approx(peak_signal_noise_ratio(t, v, data_range=1.0), rel=1e-12)
    assert value("nrmse")["nrmse"] == pytest.approx(normalized_root_mse(t, v, normalization="min-max"), rel=1e-12)
    assert value("mse")["mse"] == pytest.approx(mean_squared_error(t, v), rel=1e-12)
    assert 0 < expected_ssim < 1


def test_identical_volumes_are_perfect(pair):
    _, truth = pair
    ssim, psnr, nrmse = load_metric("ssim")(), load_metric("psnr")(), load_metric("nrmse")()
    # A gain and an offset do not matter after normalisation.
    recon = 5.0 * truth + 1.0
    assert ssim.compute(recon, truth, None, 0)["ssim"] == pytest.approx(1.0, abs=1e-6)
    assert psnr.compute(recon, truth, None, 0)["psnr_db"] > 60
    assert nrmse.compute(recon, truth, None, 0)["nrmse"] < 1e-3


def test_worse_reconstruction_scores_worse(pair):
    recon, truth = pair
    worse = gaussian_filter1d(recon, 3.0, axis=1)
    ssim, psnr = load_metric("ssim")(), load_metric("psnr")()
    assert ssim.compute(worse, truth, None, 0)["ssim"] < ssim.compute(recon, truth, None, 0)["ssim"]
    assert psnr.compute(worse, truth, None, 0)["psnr_db"] < psnr.compute(recon, truth, None, 0)["psnr_db"]


# ------------------------------------------------------------------ normalisation
def test_lsq_gain_recovers_a_known_gain(pair):
    _, truth = pair
    rng = np.random.default_rng(1)
    recon = truth / 7.5 + 1e-4 * rng.standard_normal(truth.shape)
    assert least_squares_gain(recon, truth) == pytest.approx(7.5, rel=1e-3)
    v, t = normalise_pair(recon.astype(np.float32), truth, "lsq_gain")
    assert np.allclose(v, t, atol=5e-3)
    assert t.min() == pytest.approx(0.0) and t.max() == pytest.approx(1.0)


def test_lsq_gain_keeps_an_offset_visible(pair):
    _, truth = pair
    v, t = normalise_pair(truth + 0.5, truth, "lsq_gain")
    assert np.mean(np.abs(v - t)) > 0.05  # a background offset is an error, unlike with minmax


@pytest.mark.parametrize("normalisation", ["percentile", "minmax"])
def test_independent_normalisations_ignore_gain_and_offset(pair, normalisation):
    recon, truth = pair
    v1, t1 = normalise_pair(recon, truth, normalisation)
    v2, _ = normalise_pair(4.0 * recon - 3.0, truth, normalisation)
    assert np.allclose(v1, v2, atol=1e-5)
    assert v1.min() == pytest.approx(0.0, abs=1e-6) and v1.max() == pytest.approx(1.0, abs=1e-6)
    assert t1.min() == pytest.approx(0.0, abs=1e-6) and t1.max() == pytest.approx(1.0, abs=1e-6)


def test_percentile_clips_the_brightest_and_darkest_voxels():
    rng = np.random.default_rng(2)
    volume = rng.uniform(size=(40, 50, 50)).astype(np.float32)
    volume.flat[7] = 1e6  # one hot voxel must not compress the rest of the range
    v, _ = normalise_pair(volume, volume, "percentile")
    assert np.mean(v == 0) == pytest.approx(0.10, abs=0.002)
    assert 0 < np.mean(v == 1) < 0.001
    assert np.median(v) == pytest.approx((0.5 - 0.1) / (0.9999 - 0.1), abs=0.01)


def test_constant_volume_normalises_to_zero():
    v, t = normalise_pair(np.full((4, 4, 4), 3.0), np.ones((4, 4, 4)), "minmax")
    assert not v.any() and not t.any()


def test_unknown_normalisation_is_a_parameter_error(pair):
    recon, truth = pair
    with pytest.raises(ParameterError, match="percentile, minmax, lsq_gain"):
        normalise_pair(recon, truth, "zscore")
    with pytest.raises(ParameterError, match="unknown normalisation"):
        load_metric("ssim").make_params("paper", {"normalisation": "zscore"})
    with pytest.raises(ParameterError, match="shape"):
        normalise_pair(recon, truth[:-1], "minmax")


# ------------------------------------------------------------------ FWHM
@settings(max_examples=40, deadline=None)
@given(sigma_px=st.floats(2.0, 12.0), centre_px=st.floats(-0.5, 0.5), height=st.floats(0.1, 10.0))
def test_fwhm_of_a_sampled_gaussian(sigma_px, centre_px, height):
    x = np.arange(-80, 81, dtype=float)
    values = height * np.exp(-((x - centre_px) ** 2) / (2 * sigma_px**2))
    peak = int(np.argmax(values))
    assert peak_height(values, peak) == pytest.approx(height, rel=1e-9)
    width = half_maximum_width(x, values, peak)
    assert width == pytest.approx(2 * math.sqrt(2 * math.log(2)) * sigma_px, abs=0.05)


def test_fwhm_is_nan_when_the_profile_never_falls_to_half():
    x = np.arange(20, dtype=float)
    values = np.exp(-((x - 1.0) ** 2) / 50)  # the left flank is cut by the edge
    assert math.isnan(half_maximum_width(x, values, int(np.argmax(values))))


def test_peak_height_of_a_flat_top_or_an_edge_is_the_sample():
    assert peak_height(np.array([0.0, 1.0, 1.0, 0.0]), 1) == 1.0
    assert peak_height(np.array([2.0, 1.0, 0.5]), 0) == 2.0


def test_line_profile_outside_the_box_is_nan():
    grid = EvalGrid((8, 8, 16))
    x, values = line_profile_x(np.ones(grid.shape), grid, y_um=0.0, z_um=950.0)
    assert x.shape == (16,) and np.isnan(values).all()


def test_central_beamlet_is_the_one_nearest_the_axis():
    assert central_beamlet(BEAMLETS) == Beamlet(0.0, -250.0)
    assert central_beamlet(()) is None


def test_fwhm_finds_an_advected_beamlet_and_ignores_its_neighbours():
    grid = EvalGrid((9, 32, 256))  # dx = 6 µm: the 90 µm beamlet spans 15 voxels
    volume = beamlet_volume(grid, BEAMLETS, shift_x_um=40.0)
    beamlet = central_beamlet(BEAMLETS)
    x, profile = line_profile_x(volume, grid, y_um=beamlet.y_um, z_um=0.0)
    assert profile_fwhm(x, profile, beamlet) == pytest.approx(90.0, abs=0.3)
    assert x[np.argmax(np.where(np.abs(x) < 135, profile, 0))] == pytest.approx(40.0, abs=6.0)


def test_fwhm_metric_measures_blur_in_quadrature():
    grid = EvalGrid((9, 32, 128))  # dx = 12 µm
    truth = beamlet_volume(grid, BEAMLETS)
    blur_um = 30.0
    recon = gaussian_filter1d(truth, blur_um / grid.spacing_um[0], axis=2, mode="constant")
    problem = make_problem(grid, truth[None], BEAMLETS)
    values = load_metric("fwhm")().compute(recon, truth, problem, 0)
    assert set(values) == {f"fwhm{s}_um_z{z}" for s in ("", "_truth") for z in ("-700", "0", "700")}
    expected = 2 * math.sqrt(2 * math.log(2)) * math.hypot(90.0 * SIGMA_PER_FWHM, blur_um)
    dx = grid.spacing_um[0]
    for z in ("-700", "0", "700"):
        assert values[f"fwhm_truth_um_z{z}"] == pytest.approx(90.0, abs=0.1 * dx)
        assert values[f"fwhm_um_z{z}"] == pytest.approx(expected, abs=0.1 * dx)


def test_fwhm_metric_follows_the_true_displacement_at_t1():
    grid = EvalGrid((9, 32, 256))  # dx = 6 µm
    shift = 250.0  # beyond the ±135 µm search window around the t0 centre
    truth = np.stack([beamlet_volume(grid, BEAMLETS), beamlet_volume(grid, BEAMLETS, shift_x_um=shift)])
    problem = make_problem(grid, truth, BEAMLETS)
    problem.true_displacement_um = lambda points: np.tile([shift, 0.0, 0.0], (len(points), 1))
    values = load_metric("fwhm")().compute(truth[1], truth[1], problem, 1)
    assert values["fwhm_truth_um_z0"] == pytest.approx(90.0, abs=1.0)
    assert values["fwhm_um_z700"] == pytest.approx(90.0, abs=1.0)


def test_fwhm_metric_without_beamlets_gives_nan():
    grid = EvalGrid((9, 16, 32))
    truth = np.zeros((1, *grid.shape), np.float32)
    values = load_metric("fwhm")().compute(truth[0], truth[0], make_problem(grid, truth, ()), 0)
    assert len(values) == 6 and all(math.isnan(v) for v in values.values())
