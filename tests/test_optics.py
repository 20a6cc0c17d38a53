"""The FIMic PSF model: Table 2.1 numbers, blur width against depth, rendered blur, PSF-aware projector and RLD."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.simulation.beamlets import FWHM_PER_SIGMA, BeamletArray
from bench.core.errors import ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.optics import FIMicOptics, psf_sigma_px
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.simulation.render_exact import render_exact

GEOMETRY = FIMicGeometry.default()
OPTICS = FIMicOptics()


def test_table_2_1_gives_na_0_05_per_view_and_a_186_um_depth_of_field():
    assert OPTICS.na_objective == pytest.approx(0.28)
    assert OPTICS.subaperture_mm == pytest.approx(2.0) and OPTICS.na_view == pytest.approx(0.05)
    assert OPTICS.sigma_focus_um == pytest.approx(0.21 * 0.555 / 0.05)
    assert OPTICS.depth_of_field_um == pytest.approx(4 * OPTICS.sigma_focus_um / 0.05)
    assert 180 < OPTICS.depth_of_field_um < 190


@pytest.mark.parametrize("focus", [0.0, 150.0])
def test_on_axis_blur_grows_as_documented_away_from_focus(focus):
    """σ(z)² = σ₀² + (NA_view·(z − z_f)/2)², isotropic, for the centre view (10)."""
    optics = FIMicOptics(focus_z_um=focus)
    z = np.array([-900.0, -300.0, 0.0, 150.0, 450.0, 900.0])
    cov = optics.covariance_um2(GEOMETRY.view(10), z)
    expected = optics.sigma_focus_um**2 + (0.025 * (z - focus)) ** 2
    np.testing.assert_allclose(cov[:, 0, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(cov[:, 1, 1], expected, rtol=1e-12)
    np.testing.assert_allclose(cov[:, 0, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(optics.sigma_um(GEOMETRY.view(10), focus + np.array([-200.0, 200.0])),
                               optics.sigma_um(GEOMETRY.view(10), focus + 200.0), rtol=1e-12)


def test_outer_views_blur_more_along_their_tilt():
    """The slope Jacobian widens the blur radially by 1/d_z + |d|²/d_z³ and tangentially by 1/d_z."""
    view = GEOMETRY.view(1)
    a = np.array([view.a_x, view.a_y])
    d = a / math.sqrt(1 + a @ a)
    dz = math.sqrt(1 - d @ d)
    defocus = np.linalg.eigvalsh(OPTICS.covariance_um2(view, 1000.0) - OPTICS.covariance_um2(view, 0.0))
    on_axis = (0.025 * 1000.0) ** 2
    np.testing.assert_allclose(defocus, on_axis * np.array([1 / dz**2, (1 / dz + (d @ d) / dz**3) ** 2]), rtol=1e-9)
    assert defocus[1] / on_axis > 1.08  # the outer ring is about 6 % wider radially


@pytest.mark.parametrize("z", [-800.0, 0.0, 400.0])
def test_rendered_point_blur_follows_the_model(z):
    """A thin short beamlet at depth z images with variance k²(σ_b² + σ_psf(z)²) + 1/12 px² in every view."""
    fwhm = 6.0
    beamlets = BeamletArray((Beamlet(100.0, -50.0, fwhm, z_range_um=(z - 0.5, z + 0.5)),))
    geometry = GEOMETRY.subset([1, 10])
    image = render_exact(beamlets, geometry, optics=OPTICS, slab_um=1.0).views
    k = geometry.px_per_um
    for index, view in enumerate(geometry.used_views):
        ys, xs = np.indices(image[index].shape)
        w = image[index] / image[index].sum()
        mx, my = (w * xs).sum(), (w * ys).sum()
        cov = np.array([[(w * (xs - mx) ** 2).sum(), (w * (xs - mx) * (ys - my)).sum()],
                        [(w * (xs - mx) * (ys - my)).sum(), (w * (ys - my) ** 2).sum()]])
        expected = k * k * ((fwhm / FWHM_PER_SIGMA) ** 2 * np.eye(2) + OPTICS.covariance_um2(view, z)) + np.eye(2) / 12
        np.testing.assert_allclose(cov, expected, atol=2e-3 * expected[0, 0])


def test_psf_sigma_px_from_meta_scales_with_binning_and_none_is_no_blur():
    z = np.array([-900.0, 0.0, 900.0])
    meta = OPTICS.to_meta()
    full, binned = psf_sigma_px(meta, GEOMETRY, z), psf_sigma_px(meta, GEOMETRY.binned(4), z)
    assert full.shape == (19, 3) and np.allclose(binned, full / 4)
    np.testing.assert_allclose(full[9], OPTICS.sigma_um(GEOMETRY.view(10), z) * GEOMETRY.px_per_um)
    np.testing.assert_allclose(psf_sigma_px(meta, GEOMETRY, z, focus_only=True),
                               OPTICS.sigma_focus_um * GEOMETRY.px_per_um)
    assert not psf_sigma_px({"model": "none"}, GEOMETRY, z).any() and not psf_sigma_px(None, GEOMETRY, z).any()


def _depth_projector(nz: int = 12) -> ShiftAddProjector:
    geometry = GEOMETRY.binned(8).subset([1, 10, 19])
    grid = ShiftAddProjector(geometry, nz).grid
    return ShiftAddProjector(geometry, nz, psf_sigma_px=psf_sigma_px(OPTICS.to_meta(), geometry, grid.axis_um("z")))


@pytest.mark.slow
def test_depth_dependent_psf_projector_is_a_linear_operator_with_its_adjoint():
    projector = _depth_projector()
    assert len(projector._bands) > 2
    rng = np.random.default_rng(3)
    x = rng.random(projector.shape)
    y = rng.random(projector.image_shape)
    assert np.vdot(projector.forward(x), y) == pytest.approx(np.vdot(x, projector.adjoint(y)), rel=1e-10)
    for n in range(projector.n_views):
        np.testing.assert_allclose(projector.forward_view(x, n), projector.forward(x)[n], rtol=1e-10)
        back = projector.adjoint_view(y[n], n)
        single = np.zeros_like(y)
        single[n] = y[n]
        np.testing.assert_allclose(back, projector.adjoint(single), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(projector.view_ones_adjoint(n), projector.adjoint_view(np.ones(y.shape[1:]), n),
                                   rtol=1e-5, atol=1e-6)


def test_a_constant_sigma_array_is_the_scalar_psf():
    geometry = GEOMETRY.binned(8).subset([4, 10])
    scalar = ShiftAddProjector(geometry, 9, psf_sigma_px=1.3)
    array = ShiftAddProjector(geometry, 9, psf_sigma_px=np.full((2, 9), 1.3))
    x = np.random.default_rng(0).random(scalar.shape)
    np.testing.assert_allclose(array.forward(x), scalar.forward(x), rtol=1e-12)
    with pytest.raises(ParameterError):
        ShiftAddProjector(geometry, 9, psf_sigma_px=np.full((2, 8), 1.3))
    with pytest.raises(ParameterError):
        ShiftAddProjector(geometry, 9, psf_sigma_px=-1.0)


def test_rld_reads_the_psf_model_of_the_problem():
    rld = default_registry().get("methods", "rld")
    geometry = GEOMETRY.binned(8).subset([9, 10, 11])
    problem = Problem("demo", geometry, np.ones((1, 3, 56, 56), dtype=np.float32), np.zeros(1), EvalGrid((8, 8, 8)),
                      meta={"psf": OPTICS.to_meta()})
    model = rld(rld.make_params("quick", {"psf": "model", "nz": 16})).projector(problem)
    focus = rld(rld.make_params("quick", {"psf": "focus", "nz": 16})).projector(problem)
    blind = rld(rld.make_params("quick", {"nz": 16})).projector(problem)
    assert len(model._bands) > 1 and len(focus._bands) == 1 and not blind._bands[0][2].any()
    np.testing.assert_allclose(focus._bands[0][2], OPTICS.sigma_focus_um * geometry.px_per_um)
    with pytest.raises(ParameterError):
        rld.make_params("quick", {"psf": "measured"})
    result = rld(rld.make_params("quick", {"psf": "model", "nz": 16, "iterations": 2})).reconstruct(problem)
    assert result.volumes.shape == (1, 8, 8, 8) and np.isfinite(result.volumes).all()
