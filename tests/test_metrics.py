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

from bench.core.errors import ParameterError
from bench.scoring.evaluation import Scoring
from bench.core.geometry import FIMicGeometry
from bench.scoring.normalise import least_squares_gain, normalise_pair
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.scoring.profiles import central_beamlet, half_maximum_width, line_profile_x, peak_height, profile_fwhm
from bench.core.truth import Truth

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


def scoring_of(recon: np.ndarray, truth: np.ndarray, beamlets: tuple[Beamlet, ...] = (),
               flow_map=None, z_range_um=None) -> Scoring:
    """What a metric sees when the engine scores ``recon`` against ``truth`` (volumes or stacks of them),
    on an eval grid of their shape over the default box."""
    recon, truth = np.asarray(recon), np.asarray(truth)
    truth = truth if truth.ndim == 4 else truth[None]
    recon = recon if recon.ndim == 4 else recon[None]
    grid = EvalGrid(truth.shape[1:])
    geometry = FIMicGeometry.default().binned(8)
    n = len(geometry.view_numbers)
    images = np.zeros((truth.shape[0], n, geometry.ei_size_px, geometry.ei_size_px), np.float32)
    problem = Problem("test", geometry, images, np.arange(truth.shape[0]) * 0.1, grid)
    return Scoring(problem, Truth(truth, beamlets, flow_map, z_range_um), recon)


# docs/architecture.md §3: 3 × 2 beamlets, 500 µm apart, FWHM 90 µm.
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
    params = {"normalisation": normalisation}

    def value(name: str) -> dict[str, float]:
        cls = load_metric(name)
        return cls(cls.make_params("paper", params)).compute(recon, scoring_of(recon, truth), 0)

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
    scoring = scoring_of(recon, truth)
    assert ssim.compute(recon, scoring, 0)["ssim"] == pytest.approx(1.0, abs=1e-6)
    assert psnr.compute(recon, scoring, 0)["psnr_db"] > 60
    assert nrmse.compute(recon, scoring, 0)["nrmse"] < 1e-3


def test_worse_reconstruction_scores_worse(pair):
    recon, truth = pair
    worse = gaussian_filter1d(recon, 3.0, axis=1)
    ssim, psnr = load_metric("ssim")(), load_metric("psnr")()
    bad, good = scoring_of(worse, truth), scoring_of(recon, truth)
    assert ssim.compute(worse, bad, 0)["ssim"] < ssim.compute(recon, good, 0)["ssim"]
    assert psnr.compute(worse, bad, 0)["psnr_db"] < psnr.compute(recon, good, 0)["psnr_db"]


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
    values = load_metric("fwhm")().compute(recon, scoring_of(recon, truth, BEAMLETS), 0)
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
    scoring = scoring_of(truth, truth, BEAMLETS, lambda points, i, j: points + (j - i) * np.array([shift, 0.0, 0.0]))
    values = load_metric("fwhm")().compute(truth[1], scoring, 1)
    assert values["fwhm_truth_um_z0"] == pytest.approx(90.0, abs=1.0)
    assert values["fwhm_um_z700"] == pytest.approx(90.0, abs=1.0)


def test_fwhm_metric_without_beamlets_gives_nan():
    grid = EvalGrid((9, 16, 32))
    truth = np.zeros((1, *grid.shape), np.float32)
    values = load_metric("fwhm")().compute(truth[0], scoring_of(truth, truth), 0)
    assert len(values) == 6 and all(math.isnan(v) for v in values.values())


# ------------------------------------------------------------------ beamlet mask, ghosts, elongation
def test_beamlet_mask_is_the_truth_above_10_percent_dilated_by_half_a_fwhm():
    grid = EvalGrid((4, 128, 128))  # 12 µm lateral voxels
    beamlet = (Beamlet(0.0, 0.0),)
    truth = beamlet_volume(grid, beamlet)
    mask = Truth(truth[None], beamlet).beamlet_mask(0, grid)
    x = grid.axis_um("x")
    inside = np.abs(x[mask[0, 64]])
    radius = 90.0 * SIGMA_PER_FWHM * math.sqrt(2 * math.log(10)) + 45.0  # 10 % level + FWHM/2 = 127 µm
    assert inside.max() == pytest.approx(radius, abs=18.0)  # within 1.5 voxels: the dilation is discrete


def test_mask_ssim_and_nrmse_equal_scikit_image_over_the_mask(pair):
    recon, truth = pair
    metric = load_metric("beamlet_mask")()
    scoring = scoring_of(recon, truth, BEAMLETS)
    values = metric.compute(recon, scoring, 0)
    mask = scoring.mask(0)
    v, t = normalise_pair(recon, truth, "percentile")
    _, full = structural_similarity(t, v, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, full=True)
    assert values["mask_ssim"] == pytest.approx(full[mask].mean(), rel=1e-9)
    expected = math.sqrt(mean_squared_error(t[mask].astype(np.float64), v[mask].astype(np.float64))) / np.ptp(t)
    assert values["mask_nrmse"] == pytest.approx(expected, rel=1e-9)
    assert 0 < mask.mean() < 0.5


def test_ghost_fraction_separates_a_smear_from_the_truth():
    grid = EvalGrid((16, 64, 64))
    truth = beamlet_volume(grid, BEAMLETS)
    metric = load_metric("beamlet_mask")()
    exact = metric.compute(truth, scoring_of(truth, truth, BEAMLETS), 0)["ghost_fraction"]
    smeared = gaussian_filter1d(truth, 6.0, axis=2) + 0.05  # streaks along x on a uniform floor
    ghosts = metric.compute(smeared, scoring_of(smeared, truth, BEAMLETS), 0)["ghost_fraction"]
    assert exact < 0.02 and ghosts > 0.4  # the truth keeps only its tails (coarser on 24 µm voxels)


def test_a_noise_floor_is_background_not_ghosts():
    """A uniform floor with zero-mean noise on the truth (what a classical method leaves under ``lab``) barely
    moves the ghost fraction; streaks standing out of that floor still count."""
    grid = EvalGrid((16, 64, 64))
    truth = beamlet_volume(grid, BEAMLETS)
    metric = load_metric("beamlet_mask")()
    noisy = truth + 0.05 + np.random.default_rng(0).normal(0, 0.02, truth.shape).astype(np.float32)
    floor = metric.compute(noisy, scoring_of(noisy, truth, BEAMLETS), 0)["ghost_fraction"]
    streaked = gaussian_filter1d(truth, 6.0, axis=2) + (noisy - truth)
    streaks = metric.compute(streaked, scoring_of(streaked, truth, BEAMLETS), 0)["ghost_fraction"]
    assert floor < 0.03 and streaks > 0.3


def test_background_level_and_grain_relative_to_the_signal():
    grid = EvalGrid((16, 64, 64))
    truth = beamlet_volume(grid, BEAMLETS)
    metric = load_metric("background")()

    def measured(volume: np.ndarray) -> dict[str, float]:
        return metric.compute(volume, scoring_of(volume, truth, BEAMLETS), 0)

    exact = measured(truth)
    assert exact["background_level"] == pytest.approx(0, abs=1e-3) and exact["background_rms"] < 1e-3
    flat = measured(np.full_like(truth, 3.0))
    assert flat["background_level"] == pytest.approx(1.0) and flat["background_rms"] == 0.0
    core = truth >= 0.5 * truth.max()
    noise = np.random.default_rng(1).normal(0, 0.02, truth.shape).astype(np.float32)
    noisy = measured(2 * (truth + 0.1 + noise))  # the figures do not depend on the volume's scale
    signal = float((truth + 0.1 + noise)[core].mean())
    assert noisy["background_level"] == pytest.approx(0.1 / signal, rel=0.05)
    assert noisy["background_rms"] == pytest.approx(0.02 / signal, rel=0.05)


def _finite_beamlets(grid: EvalGrid, half_length_um: float, smear_um: float = 0.0) -> np.ndarray:
    """The beamlets cut to |z| ≤ half_length (a smooth cut: a Gaussian of ``smear_um`` along z, or hard)."""
    z = grid.axis_um("z")
    if smear_um > 0:
        from scipy.special import erf

        s = smear_um * math.sqrt(2)
        weight = 0.5 * (erf((z + half_length_um) / s) - erf((z - half_length_um) / s))
    else:
        weight = (np.abs(z) <= half_length_um).astype(float)
    return (beamlet_volume(grid, BEAMLETS) * weight[:, None, None]).astype(np.float32)


def test_elongation_of_finite_beamlets():
    grid = EvalGrid((120, 32, 64))  # 15 µm slices
    truth = _finite_beamlets(grid, 300.0, smear_um=10.0)
    metric = load_metric("elongation")()
    exact = metric.compute(truth, scoring_of(truth, truth, BEAMLETS, z_range_um=(-300.0, 300.0)), 0)
    assert exact["axial_length_truth_um"] == pytest.approx(600.0, abs=15.0)
    assert exact["elongation_um"] == pytest.approx(0.0, abs=1e-6) and exact["peak_variation"] < 0.05
    longer = _finite_beamlets(grid, 400.0, smear_um=10.0)  # reconstructed 200 µm too long
    values = metric.compute(longer, scoring_of(longer, truth, BEAMLETS, z_range_um=(-300.0, 300.0)), 0)
    assert values["elongation_um"] == pytest.approx(200.0, abs=15.0)
    assert values["axial_length_um"] == pytest.approx(values["axial_length_truth_um"] + values["elongation_um"])


def test_elongation_is_undefined_for_beamlets_through_the_volume():
    grid = EvalGrid((30, 32, 64))
    truth = beamlet_volume(grid, BEAMLETS)
    values = load_metric("elongation")().compute(truth, scoring_of(truth, truth, BEAMLETS, z_range_um=(-900, 900)), 0)
    assert all(math.isnan(v) for v in values.values())


def test_a_z_smear_of_finite_beamlets_reaches_the_volume_faces():
    grid = EvalGrid((60, 32, 64))
    truth = _finite_beamlets(grid, 300.0)
    smear = np.broadcast_to(truth.sum(axis=0), truth.shape).astype(np.float32)
    values = load_metric("elongation")().compute(smear, scoring_of(smear, truth, BEAMLETS, z_range_um=(-300, 300)), 0)
    assert values["axial_length_um"] == pytest.approx(1800.0)  # the box height: a lower bound


def test_a_z_smear_of_tilted_beamlets_is_measured_along_its_own_axis():
    """Tilted 10° in x and 600 µm long: the truth measured along its own tilted axis is 600 µm long; its z-smear,
    a slab along z that the tilted line leaves after about 4 FWHM·cot 10°, reaches both faces along its own axis."""
    grid = EvalGrid((60, 64, 64))
    tilted = tuple(Beamlet(b.x_um, b.y_um, tilt_deg=10.0, z_range_um=(-300.0, 300.0)) for b in BEAMLETS)
    points = grid.points_um()
    volume = np.zeros(grid.shape)
    for b in tilted:
        cx, cy = b.centre_um(points[..., 2])
        sigma = b.fwhm_um * SIGMA_PER_FWHM
        volume += np.exp(-((points[..., 0] - cx) ** 2 + (points[..., 1] - cy) ** 2) / (2 * sigma**2))
    truth = (volume * (np.abs(points[..., 2]) <= 300.0)).astype(np.float32)
    metric = load_metric("elongation")()
    exact = metric.compute(truth, scoring_of(truth, truth, tilted, z_range_um=(-300, 300)), 0)
    assert exact["axial_length_um"] == pytest.approx(600.0, abs=31.0) and exact["axial_length_error_um"] < 1.0
    smear = np.broadcast_to(truth.mean(axis=0), truth.shape).astype(np.float32)
    values = metric.compute(smear, scoring_of(smear, truth, tilted, z_range_um=(-300, 300)), 0)
    assert values["axial_length_um"] == pytest.approx(1800.0)


def test_velocity_metric_scores_every_pair_of_consecutive_instants():
    """Three instants of a Poiseuille-like shear: each pair's displacement is recovered against the flow map."""
    grid = EvalGrid((16, 64, 64))  # 24 µm lateral voxels, like the quick grid
    u_max, height, dt = 400.0, 1800.0, 0.1

    def flow_map(points, i, j):
        moved = np.array(points, dtype=float)
        moved[:, 0] += u_max * (1 - (2 * moved[:, 2] / height) ** 2) * (j - i) * dt
        return moved

    z = grid.axis_um("z")
    stack = []
    for instant in range(3):
        shift = u_max * (1 - (2 * z / height) ** 2) * instant * dt
        stack.append(np.stack([beamlet_volume(EvalGrid((1, 64, 64)), BEAMLETS, s)[0] for s in shift]))
    stack = np.stack(stack)
    scoring = scoring_of(stack, stack, BEAMLETS, flow_map)
    values, table = load_metric("velocity")().compute_pair(stack, scoring)
    assert sorted(table["pair"].unique()) == [0, 1] and set(table["source"]) == {"recon", "truth"}
    assert values["velocity_rejected_frac"] == 0 and values["velocity_rms_pct"] < 1.0
    assert values["velocity_scored_slices"] == 2 * len(BEAMLETS) * grid.shape[0]


def test_the_truth_floor_of_a_pair_metric_is_measured_once_per_evaluator():
    """The floor depends on the truth alone: stacks scored with one floor cache measure the truth once."""
    import pandas as pd
    from bench.scoring.evaluation import over_pairs_with_floor

    truth = np.random.default_rng(0).random((2, 4, 4, 4)).astype(np.float32)
    measured = []

    def pair_table(stack, i):
        measured.append(stack is truth)
        return pd.DataFrame({"d": [float(stack[i + 1].mean() - stack[i].mean())]})

    def errors(table):
        return {"d": float(table["d"].sum())}

    first = scoring_of(truth * 0.5, truth)
    second = Scoring(first.problem, first.truth, truth * 2, floors=first.floors)
    for scoring in (first, second):
        values, table = over_pairs_with_floor(scoring.volumes, scoring, pair_table, errors)
        assert values["truth_d"] == pytest.approx(float(truth[1].mean() - truth[0].mean()))
        assert set(table["source"]) == {"recon", "truth"}
    assert measured == [False, True, False]  # the truth measured for the first stack only
