"""The exact renderer: conservation, O(h²) convergence, agreement with Monte Carlo (1/√N) and the projector."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bench.simulation.beamlets import BeamletArray, sigma_um
from bench.recon.classical import isotropic_nz, resample
from bench.core.geometry import FIMicGeometry
from bench.simulation.presets import THESIS_SMOOTHING_PX
from bench.core.problem import EvalGrid
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.simulation.render_exact import paste, quadrature, render_exact
from bench.simulation.synthesis import SynthesisParams, ground_truth, render_instant
from bench.simulation.tags import tagged

GEOMETRY = FIMicGeometry.default()
VIEWS = GEOMETRY.subset([1, 10, 19])
POISEUILLE = default_registry().get("datasets", "poiseuille")


def _poiseuille_t1():
    params = POISEUILLE.make_params("quick")
    case = POISEUILLE().case(params)
    return params.beamlet_array(), case.transport(case.times_s[1])


def test_every_view_carries_the_beamlets_mass_and_the_sensor_holds_the_views():
    """Beamlets well inside the field of view: each EI holds all their mass (the field stop cuts none)."""
    beamlets = BeamletArray.grid(spacing_um=300.0)
    rendering = render_exact(beamlets, GEOMETRY)
    mass = sum(beamlets.volume_um3(b) for b in beamlets.beamlets)
    np.testing.assert_allclose(rendering.views.sum(axis=(1, 2)) * GEOMETRY.um_per_px**2, mass, rtol=1e-7)
    np.testing.assert_allclose(rendering.sensor, paste(rendering.views, GEOMETRY))
    for view, image in zip(GEOMETRY.used_views, rendering.views):
        np.testing.assert_array_equal(GEOMETRY.crop(rendering.sensor, view), image)  # no overlap reaches the tags
    again = render_exact(beamlets, GEOMETRY)
    assert again.views.tobytes() == rendering.views.tobytes()


@pytest.mark.parametrize(("moved", "order"), [(False, 4), (True, 2)])
def test_slab_quadrature_converges_with_the_slab_thickness(moved, order):
    """Straight beamlets converge as h⁴ (each slab carries its h²/12 axial variance), advected ones as h²
    (the flow map's curvature over a slab)."""
    beamlets, transport = _poiseuille_t1()
    transport = transport if moved else None
    reference = render_exact(beamlets, VIEWS, slab_um=2.5, transport=transport).views
    errors = [np.abs(render_exact(beamlets, VIEWS, slab_um=h, transport=transport).views - reference).max()
              for h in (40.0, 20.0, 10.0)]
    ratios = np.array([errors[0] / errors[1], errors[1] / errors[2]])
    assert np.all((0.75 * 2**order < ratios) & (ratios < 1.4 * 2**order)), ratios
    assert errors[2] < 1e-5 * reference.max()  # the default 10 µm slabs


@pytest.mark.slow
def test_cross_section_lattice_keeps_the_profile():
    """Splitting the Gaussian cross-section into a lattice of smaller pieces changes the image by < 10⁻⁴."""
    beamlets, transport = _poiseuille_t1()
    pieces, covariances, masses = quadrature(beamlets, slab_um=100.0, cross_nodes=11)
    sigma2 = sigma_um(beamlets.beamlets[0]) ** 2
    one = pieces[: 11 * 11]  # one slab of the first beamlet
    weights = masses[: 11 * 11] / masses[: 11 * 11].sum()
    spread = np.average((one[:, :2] - np.average(one[:, :2], axis=0, weights=weights)) ** 2, axis=0, weights=weights)
    np.testing.assert_allclose(spread + covariances[0, 0, 0], sigma2, rtol=1e-12)  # exact second moment
    whole = render_exact(beamlets, VIEWS, transport=transport).views
    split = render_exact(beamlets, VIEWS, transport=transport, cross_nodes=11).views
    assert np.abs(split - whole).max() < 1e-4 * whole.max()


def _monte_carlo(beamlets, transport, points: int) -> np.ndarray:
    params = replace(SynthesisParams(grid=16), batch_points=points, max_points=points)
    return render_instant(beamlets, VIEWS, params=params, transport=transport).views


@pytest.mark.parametrize("case", ["t0-tilted", "t1-poiseuille"])
def test_monte_carlo_converges_to_the_exact_images_as_one_over_root_n(case):
    """‖MC_N − exact‖ halves when N quadruples: MC differs from it by its sampling noise alone."""
    if case == "t0-tilted":
        beamlets = BeamletArray.grid(tilt_deg=8.0, azimuth_deg=30.0, length_um=1200.0)
        transport = None
    else:
        beamlets, transport = _poiseuille_t1()
    exact = render_exact(beamlets, VIEWS, transport=transport).views
    rms = [math.sqrt(np.mean((_monte_carlo(beamlets, transport, n) - exact) ** 2)) for n in (20_000, 80_000)]
    assert 1.75 < rms[0] / rms[1] < 2.25, rms
    assert rms[1] < 0.05 * exact.max()


def test_the_thesis_smoothing_lowers_the_monte_carlo_noise_and_keeps_the_mass():
    """σ = 1 px on both renderers: the Monte Carlo images come closer to the exact ones (noise ≈ ×0.3)."""
    beamlets = BeamletArray.grid()
    params = SynthesisParams(grid=16, preset="thesis", batch_points=20_000, max_points=20_000)
    assert params.blur_sigma_px == THESIS_SMOOTHING_PX == 1.0
    raw = replace(params, blur_sigma_px=0.0)
    error = {}
    for name, p in (("smoothed", params), ("raw", raw)):
        monte_carlo = render_instant(beamlets, VIEWS, params=p).views
        exact = render_exact(beamlets, VIEWS, blur_sigma_px=p.blur_sigma_px).views
        assert monte_carlo.sum() == pytest.approx(exact.sum(), rel=0.02)
        error[name] = math.sqrt(np.mean((monte_carlo - exact) ** 2)) / exact.max()
    assert error["smoothed"] < 0.5 * error["raw"], error


@pytest.mark.parametrize("instant", [0, 1])
def test_projector_of_the_ground_truth_reproduces_the_exact_views(instant):
    """A·(truth on a 96³ grid) matches the exact views binned 4× to < 0.5 % (Monte Carlo: < 1.5 %)."""
    params = POISEUILLE.make_params("quick", {"grid": 96})
    case = POISEUILLE().case(params)
    beamlets, grid = params.beamlet_array(), params.eval_grid()
    t = case.times_s[instant]
    truth = ground_truth(beamlets, grid, flow=case.flow, t_s=t, max_step_s=case.max_step_s)
    geometry = GEOMETRY.subset([1, 5, 10, 12, 19])
    views = FIMicGeometry.bin_image(render_exact(beamlets, geometry, transport=case.transport(t)).views, 4)
    binned = geometry.binned(4)
    projector = ShiftAddProjector(binned, isotropic_nz(binned, grid.bounds_um), bounds_um=grid.bounds_um)
    predicted = projector.forward(resample(truth, grid, projector.grid).astype(np.float32))
    gain = float(np.vdot(predicted, views) / np.vdot(predicted, predicted))
    assert np.sqrt(np.mean((gain * predicted - views) ** 2)) / np.ptp(views) < 0.005
    assert gain == pytest.approx(projector.grid.spacing_um[2] * 16, rel=0.02)


def test_tags_widen_by_diffusion_keep_their_mass_and_decay():
    beamlets = BeamletArray.grid()
    state, amplitude = tagged(beamlets, 0.1, diffusion_um2_s=414.0, signal_ratio_t1=0.8, t1_s=0.1)
    sigma0, sigma1 = sigma_um(beamlets.beamlets[0]), sigma_um(state.beamlets[0])
    assert sigma1**2 == pytest.approx(sigma0**2 + 2 * 414.0 * 0.1)
    assert amplitude == pytest.approx(0.8 * sigma0**2 / sigma1**2)
    before = render_exact(beamlets, VIEWS).views.sum()
    after = render_exact(state, VIEWS, amplitude=amplitude).views.sum()
    assert after == pytest.approx(0.8 * before, rel=1e-7)
    truth = amplitude * ground_truth(state, EvalGrid((8, 64, 64)))
    assert truth.max() == pytest.approx(amplitude, rel=0.05)
    assert tagged(beamlets, 0.0, diffusion_um2_s=414.0, signal_ratio_t1=0.8, t1_s=0.1)[1] == 1.0
