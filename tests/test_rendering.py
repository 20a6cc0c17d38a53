"""Orthographic rays, box clipping, line-integral rendering, encodings and the field."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import erf

from bench.core.geometry import FIMicGeometry
from bench.neural.field import NeuralField
from bench.neural.fourier_encoding import FourierEncoding
from bench.neural.rays import RayTable, clip_to_box, pixel_rays, stratified_depths, view_direction
from bench.neural.render import render
from bench.core.problem import DEFAULT_BOUNDS_UM

SIGMA_UM = 90.0 / (2 * math.sqrt(2 * math.log(2)))


def gaussian_beamlet_integral(x0, y0, a_x, a_y, z0, z1, xc, yc, sigma):
    """∫_{z0}^{z1} exp(−|(x0 − a_x z, y0 − a_y z) − (xc, yc)|²/(2σ²)) dz in closed form (erf)."""
    p, q = x0 - xc, y0 - yc
    a = a_x**2 + a_y**2
    b = p * a_x + q * a_y
    c = p**2 + q**2
    z_star = b / a
    scale = math.sqrt(a) / (math.sqrt(2) * sigma)
    return (math.exp(-(c - b * b / a) / (2 * sigma**2)) * sigma * math.sqrt(math.pi / (2 * a))
            * (erf(scale * (z1 - z_star)) - erf(scale * (z0 - z_star))))


def beamlet_field(xc, yc):
    def field(points, t):
        return torch.exp(-((points[:, 0] - xc) ** 2 + (points[:, 1] - yc) ** 2) / (2 * SIGMA_UM**2))
    return field


def _one_ray(x0, y0, a_x, a_y, z0, z1):
    f = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    return f(x0), f(y0), f(a_x), f(a_y), f(z0), f(z1), torch.zeros(1, dtype=torch.float64)


def test_line_integral_of_gaussian_beamlet_along_oblique_ray_matches_closed_form():
    # A ray tilted by about 10° crossing a beamlet at (120, −40) µm near z = 300 µm.
    a_x, a_y = 0.15, -0.08
    x0, y0 = 120 + a_x * 300 + 20, -40 + a_y * 300 - 10
    ray = _one_ray(x0, y0, a_x, a_y, -900.0, 900.0)
    exact = gaussian_beamlet_integral(x0, y0, a_x, a_y, -900.0, 900.0, 120.0, -40.0, SIGMA_UM)
    assert exact > 100  # the ray really crosses the beamlet (path inside ≈ 2σ/tan θ)
    midpoints = render(beamlet_field(120.0, -40.0), *ray, samples=4000)
    assert float(midpoints) == pytest.approx(exact, rel=1e-5)
    # Jittered strata are an unbiased estimate: their mean converges to the same value.
    g = torch.Generator().manual_seed(0)
    many = _one_ray(x0, y0, a_x, a_y, -900.0, 900.0)
    draws = torch.stack([render(beamlet_field(120.0, -40.0), *many, samples=64, generator=g) for _ in range(400)])
    assert float(draws.mean()) == pytest.approx(exact, rel=0.01)


def test_constant_field_renders_path_depth():
    ray = _one_ray(0.0, 0.0, 0.2, 0.1, -300.0, 500.0)
    value = render(lambda p, t: torch.full((p.shape[0],), 2.5, dtype=p.dtype), *ray, samples=7)
    assert float(value) == pytest.approx(2.5 * 800.0)


@pytest.mark.parametrize("binning", [1, 4])
def test_pixel_ray_projects_back_onto_its_pixel_at_every_depth(binning):
    geometry = FIMicGeometry.default().binned(binning)
    rng = np.random.default_rng(binning)
    n = geometry.ei_size_px
    for view in geometry.used_views:
        u, v = rng.integers(0, n, 20), rng.integers(0, n, 20)
        origin = pixel_rays(geometry, view, u, v)
        for z in (-900.0, -123.4, 0.0, 900.0):
            points = origin + z * view_direction(view)
            pu, pv = geometry.project_ei(points, view)
            np.testing.assert_allclose(pu, u, atol=1e-9)
            np.testing.assert_allclose(pv, v, atol=1e-9)


def test_clip_to_box_gives_entry_and_exit_on_the_box_faces():
    bounds = DEFAULT_BOUNDS_UM
    direction = np.array([-0.2, 0.1, 1.0])
    origin = np.array([[700.0, 0.0, 0.0], [0.0, 0.0, 0.0], [5000.0, 0.0, 0.0]])
    near, far, hit = clip_to_box(origin, direction, bounds)
    assert hit.tolist() == [True, True, False]
    # Ray 0 enters through x = 768 (z = −340), ray 1 spans the full depth.
    assert near[0] == pytest.approx(-340.0) and far[0] == pytest.approx(900.0)
    assert (near[1], far[1]) == (-900.0, 900.0)
    assert (near[2], far[2]) == (0.0, 0.0)
    vertical = np.array([0.0, 0.0, 1.0])
    near, far, hit = clip_to_box(np.array([[800.0, 0.0, 0.0], [10.0, 5.0, 0.0]]), vertical, bounds)
    assert hit.tolist() == [False, True] and far[1] - near[1] == 1800.0


def test_ray_table_covers_every_view_pixel():
    geometry = FIMicGeometry.default().binned(8).subset([1, 10])
    table = RayTable.from_geometry(geometry, (56, 56), DEFAULT_BOUNDS_UM)
    assert table.shape == (2, 56, 56) and table.n_rays == 2 * 56 * 56
    assert bool((table.z_far_um[table.hit] > table.z_near_um[table.hit]).all())
    assert float(table.a_x[1]) == 0.0  # view 10 is the centre, its rays are vertical
    centre = slice(56 * 56, 2 * 56 * 56)
    assert bool(table.hit[centre].all())
    assert float(table.z_far_um[centre].max() - table.z_near_um[centre].min()) == pytest.approx(1800.0)


def test_stratified_depths_cover_the_interval():
    near, far = torch.tensor([-900.0, 0.0]), torch.tensor([900.0, 10.0])
    z, dz = stratified_depths(near, far, 9)
    torch.testing.assert_close(dz, torch.tensor([200.0, 10 / 9]))
    torch.testing.assert_close(z[0], torch.linspace(-800.0, 800.0, 9))
    zr, _ = stratified_depths(near, far, 9, torch.Generator().manual_seed(0))
    lower = near[:, None] + torch.arange(9) * dz[:, None]
    assert bool(((zr >= lower) & (zr <= lower + dz[:, None])).all())


def test_fourier_encoding_formula():
    encoding = FourierEncoding(12)
    x = torch.tensor([[0.1, 0.25, 0.7]])
    out = encoding(x)
    assert out.shape == (1, 75) == (1, encoding.n_output_dims)
    k = torch.arange(12, dtype=torch.float32)
    torch.testing.assert_close(out[0, :3], x[0])
    torch.testing.assert_close(out[0, 3 + 12 : 3 + 24], torch.sin(2**k * math.pi * 0.25))  # y block of sines
    torch.testing.assert_close(out[0, 3 + 36 + 24 :], torch.cos(2**k * math.pi * 0.7))  # z block of cosines


def test_field_is_non_negative_and_normalises_the_box():
    torch.manual_seed(0)
    field = NeuralField(FourierEncoding(4), depth=2, width=16, bounds_um=DEFAULT_BOUNDS_UM)
    corners = torch.tensor([[-768.0, -768.0, -900.0], [768.0, 768.0, 900.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(field.normalise(corners), torch.tensor([[0.0] * 3, [1.0] * 3, [0.5] * 3]))
    with torch.no_grad():
        field.network[-1].bias.fill_(-50.0)  # far into the negative: output still ≥ 0 and finite
        values = field(torch.rand(1000, 3) * 1000 - 500, torch.rand(1000))
    assert bool((values >= 0).all()) and bool(torch.isfinite(values).all())
    field.set_output_level(0.03)
    torch.testing.assert_close(torch.nn.functional.softplus(field.network[-1].bias), torch.tensor([0.03]))
