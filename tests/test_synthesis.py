"""Monte Carlo splatting and analytic ground truth: conservation, determinism, convergence, known profiles."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.signal import peak_widths
from scipy.special import erf

from bench.simulation.beamlets import BeamletArray, sigma_um
from bench.simulation.channel_turbulence import SyntheticChannelFlow
from bench.simulation.flows import PoiseuilleFlow, StagnationFlow, advect
from bench.core.geometry import FIMicGeometry
from bench.core.problem import Beamlet, EvalGrid
from bench.simulation.synthesis import (
    SynthesisParams,
    convergence_table,
    ground_truth,
    plot_convergence,
    render_instant,
    splat,
)

GEOMETRY = FIMicGeometry.default()


def _inside_points(n: int, seed: int = 0) -> np.ndarray:
    """Points whose projections stay inside their own EI in every view (|x|, |y| ≤ 300 µm)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(-900, 900, n)])


def _empty(geometry: FIMicGeometry) -> tuple[np.ndarray, np.ndarray]:
    n = geometry.ei_size_px
    return np.zeros(geometry.sensor_shape), np.zeros((len(geometry.used_views), n, n))


def test_splat_conserves_weight_and_fills_sensor_and_views_alike():
    points = _inside_points(5000)
    sensor, views = _empty(GEOMETRY)
    splat(points, 1.0, GEOMETRY, sensor, views)
    assert sensor.sum() == views.sum() == 5000 * 19
    for i, view in enumerate(GEOMETRY.used_views):
        np.testing.assert_array_equal(GEOMETRY.crop(sensor, view), views[i])
    # Independent reference for one view: a histogram with bins centred on the integer pixels.
    view = GEOMETRY.view(10)
    u, v = GEOMETRY.project(points, view)
    h, w = GEOMETRY.sensor_shape
    hist, _, _ = np.histogram2d(v, u, bins=(np.arange(h + 1) - 0.5, np.arange(w + 1) - 0.5))
    np.testing.assert_array_equal(GEOMETRY.crop(hist, view), views[GEOMETRY.view_numbers.index(10)])


def test_splat_drops_points_off_the_sensor_and_off_their_ei():
    sensor, views = _empty(GEOMETRY)
    splat(np.array([[1e6, 0.0, 0.0], [0.0, -1e6, 0.0]]), 1.0, GEOMETRY, sensor, views)
    assert sensor.sum() == 0 and views.sum() == 0
    # 700 µm off-axis at z = 900 µm leaves the 1537 µm EI of the tilted views, not the sensor.
    sensor, views = _empty(GEOMETRY)
    splat(np.array([[700.0, 0.0, 900.0]]), 1.0, GEOMETRY, sensor, views)
    assert sensor.sum() == 19 and 0 < views.sum() < 19


def test_pixels_hold_line_integrals():
    """Σ pixels × s² of a view = Σ_b ∫E₀ dV, and the central view sees ∫E dz ≈ 1800 µm at a beamlet."""
    params = SynthesisParams(batch_points=30_000, max_points=60_000)
    beamlets = params.beamlet_array()
    geometry = GEOMETRY.subset((10, 1))
    rendering = render_instant(beamlets, geometry, params=params)
    total = sum(beamlets.volume_um3(b) for b in beamlets.beamlets)
    assert rendering.views[0].sum() * geometry.um_per_px**2 == pytest.approx(total, rel=1e-12)
    # Mean over 7 × 7 px (±11.8 µm) around each axis: length × mean of the Gaussian over the block.
    half = 3.5 * geometry.um_per_px
    block_mean = (np.sqrt(2 * np.pi) * sigma_um(beamlets.beamlets[0]) * erf(half / (np.sqrt(2) * sigma_um(
        beamlets.beamlets[0]))) / (2 * half)) ** 2
    means = []
    for b in beamlets.beamlets:
        u, v = geometry.project_ei(np.array([[b.x_um, b.y_um, 0.0]]), geometry.view(10))
        iu, iv = int(np.rint(u[0])), int(np.rint(v[0]))
        means.append(rendering.views[0][iv - 3 : iv + 4, iu - 3 : iu + 4].mean())
    # Monte Carlo noise: about 1.7 % per block, 0.7 % for the mean of the six.
    np.testing.assert_allclose(means, 1800.0 * block_mean, rtol=0.07)
    assert np.mean(means) == pytest.approx(1800.0 * block_mean, rel=0.025)


def test_rendering_is_deterministic_for_a_seed():
    geometry = GEOMETRY.binned(4).subset((9, 10, 11))
    params = SynthesisParams(batch_points=2000, max_points=8000, tolerance=1e-6)
    beamlets = params.beamlet_array()
    a = render_instant(beamlets, geometry, params=params)
    b = render_instant(beamlets, geometry, params=params)
    c = render_instant(beamlets, geometry, params=replace(params, seed=1))
    assert a.sensor.tobytes() == b.sensor.tobytes() and a.views.tobytes() == b.views.tobytes()
    assert a.history == b.history
    assert a.views.tobytes() != c.views.tobytes()


def test_sampling_stops_below_the_tolerance():
    params = SynthesisParams()  # thesis: batches of 10 000, 0.5 %
    rendering = render_instant(params.beamlet_array(), GEOMETRY, params=params)
    changes = [c for _, c in rendering.history]
    assert rendering.converged
    assert changes[-1] < 0.005 and all(c >= 0.005 for c in changes[:-1])
    assert [p for p, _ in rendering.history] == list(range(20_000, rendering.points_per_beamlet + 1, 10_000))
    assert 40_000 <= rendering.points_per_beamlet <= 120_000  # thesis: 60 000 per beamlet


def test_sampling_stops_at_the_maximum():
    geometry = GEOMETRY.binned(4).subset((10,))
    params = SynthesisParams(batch_points=1000, max_points=5000, tolerance=1e-9)
    rendering = render_instant(params.beamlet_array(), geometry, params=params)
    assert not rendering.converged and rendering.points_per_beamlet == 5000 and len(rendering.history) == 4


def test_blur_keeps_the_total_and_lowers_the_noise():
    geometry = GEOMETRY.subset((10,))
    params = SynthesisParams(batch_points=5000, max_points=5000)
    sharp = render_instant(params.beamlet_array(), geometry, params=params)
    blurred = render_instant(params.beamlet_array(), geometry, params=replace(params, blur_sigma_px=1.5))
    assert blurred.views.sum() == pytest.approx(sharp.views.sum(), rel=1e-9)
    assert blurred.views.max() < sharp.views.max()


def test_poiseuille_image_shifts_by_the_depth_averaged_displacement():
    """The central view integrates along z: the beamlet's image moves by ⟨u(z)⟩·t = (2/3)·u_max·t."""
    flow = PoiseuilleFlow()
    geometry = GEOMETRY.subset((10,))
    params = SynthesisParams(batch_points=20_000, max_points=40_000, tolerance=1e-9)
    beamlets = BeamletArray((Beamlet(0.0, -250.0),))
    images = [render_instant(beamlets, geometry, params=params, transport=transport).views[0]
              for transport in (None, lambda p: advect(flow, p, 0.0, 0.1, max_step_s=0.1))]
    cols = np.arange(geometry.ei_size_px)
    shifts = [np.sum(image * cols[None, :]) / image.sum() for image in images]
    assert (shifts[1] - shifts[0]) * geometry.um_per_px == pytest.approx(2 / 3 * 40.0, abs=0.3)


def test_ground_truth_fwhm_is_90_um():
    beamlets = BeamletArray.grid()
    grid = EvalGrid((1, 1, 401), ((-200.5, 200.5), (-250.5, -249.5), (-0.5, 0.5)))  # 1 µm along x
    profile = ground_truth(beamlets, grid)[0, 0].astype(np.float64)
    width = peak_widths(profile, [int(np.argmax(profile))], rel_height=0.5)[0][0]
    assert width == pytest.approx(90.0, abs=1.0)
    assert profile.max() == pytest.approx(1.0, abs=1e-4)
    assert sigma_um(beamlets.beamlets[0]) == pytest.approx(90.0 / 2.3548, rel=1e-4)


def test_ground_truth_of_poiseuille_moves_each_depth_by_u_of_z_t():
    flow = PoiseuilleFlow()
    beamlets = BeamletArray.grid()
    grid = EvalGrid((9, 1, 441), ((-200.5, 240.5), (-250.5, -249.5), (-900.0, 900.0)))
    volume = ground_truth(beamlets, grid, flow=flow, t_s=0.1, max_step_s=0.1)[:, 0].astype(np.float64)
    x = grid.axis_um("x")
    centre = (volume * x).sum(axis=1) / volume.sum(axis=1)
    expected = flow.streamwise_um_s(grid.axis_um("z")) * 0.1  # 40 µm on the centreline
    np.testing.assert_allclose(centre, expected, atol=1.0)
    assert centre[4] == pytest.approx(40.0, abs=1.0)


def test_lattice_inverse_map_matches_the_exact_one_near_the_wall():
    """Channel flow, t₁ = 0.013 δ/U_b: the truth from the refined lattice (map_stride 16) is the per-voxel
    exact one within 0.5 % of the peak (the map within 0.2 µm), from the wall (finest structures and
    strongest shear) up to y⁺ = 55."""
    channel = SyntheticChannelFlow(seed=0)
    t1 = 0.013 * channel.convective_time_s
    grid = EvalGrid((16, 96, 96), ((-288.0, 288.0), (-538.0, 38.0), (-900.0, -804.0)))  # 6 µm voxels, y⁺ 0–55
    beamlets = BeamletArray.grid()
    kwargs = dict(flow=channel, t_s=t1, max_step_s=0.00325 * channel.convective_time_s)
    exact = ground_truth(beamlets, grid, stride=1, **kwargs)
    lattice = ground_truth(beamlets, grid, stride=16, **kwargs)
    assert exact.max() > 0.9
    assert np.abs(lattice - exact).max() < 0.005  # 0.2 µm at the steepest slope of E₀ is 0.3 %
    assert np.abs(lattice - exact).mean() < 1e-4


@pytest.mark.parametrize("kind", ["poiseuille", "stagnation"])
def test_lattice_inverse_map_is_exact_for_polynomial_maps(kind):
    """Poiseuille's map is a parabola in z, the stagnation flow's is linear in x, y: local cubics are exact."""
    flow, t1, step = ((PoiseuilleFlow(), 0.1, 0.1) if kind == "poiseuille"
                      else (StagnationFlow(strain_rate_s=350.0), 200e-6, 50e-6))
    grid = EvalGrid((8, 64, 64), ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0)))
    beamlets = BeamletArray.grid()
    exact = ground_truth(beamlets, grid, flow=flow, t_s=t1, max_step_s=step, stride=1)
    coarse = ground_truth(beamlets, grid, flow=flow, t_s=t1, max_step_s=step, stride=16)
    assert exact.max() > 0.9
    np.testing.assert_allclose(coarse, exact, atol=2e-5)


def test_convergence_table_and_plot(tmp_path):
    table = convergence_table([[(20_000, 0.02), (30_000, 0.004)], [(20_000, 0.03)]])
    assert list(table.columns) == ["instant", "points_per_beamlet", "rms_change"] and len(table) == 3
    assert isinstance(table, pd.DataFrame)
    plot_convergence(table, 0.005, tmp_path / "c.png", times_s=[0.0, 0.1])
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
