"""Shift-and-add projector: operator contract, construction from shifts, weights, grid."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage
import torch

from bench.core.errors import BenchError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.recon.projector import (_ROW_BLOCK, _SLICE_BLOCK, ShiftAddProjector, _adjoint_kernel, _forward_kernel,
                             recon_grid)

BASE = FIMicGeometry.default()
# (geometry, nz, bounds): binned 8 and 4, view subsets, an off-centre box.
CASES = {
    "b8-5views": (BASE.binned(8).subset([1, 4, 10, 16, 19]), 15, None),
    "b4-3views": (BASE.binned(4).subset([2, 10, 18]), 9, None),
    "b8-all": (BASE.binned(8), 7, None),
    "b8-offbox": (BASE.binned(8).subset([3, 8, 12, 17]), 11, ((-400.0, 300.0), (-300.0, 500.0), (-500.0, 700.0))),
}


def _projector(case: str, psf_sigma_px: float = 0.0) -> ShiftAddProjector:
    geometry, nz, bounds = CASES[case]
    kwargs = {} if bounds is None else {"bounds_um": bounds}
    return ShiftAddProjector(geometry, nz, psf_sigma_px=psf_sigma_px, **kwargs)


def _operators(case: str):
    """(name, forward, adjoint, input shape, output shape) of every linear operator of a case."""
    plain, blurred = _projector(case), _projector(case, psf_sigma_px=1.3)
    last = plain.n_views - 1
    yield "A", plain.forward, plain.adjoint, plain.shape, plain.image_shape
    for p, tag in ((plain, ""), (blurred, "+psf")):
        for n in (0, last):
            yield (f"A_{n}{tag}", lambda x, p=p, n=n: p.forward_view(x, n),
                   lambda y, p=p, n=n: p.adjoint_view(y, n), p.shape, p.image_shape[1:])
    yield "A+psf", blurred.forward, blurred.adjoint, blurred.shape, blurred.image_shape

    def torch_forward(x):
        return plain.project_torch(torch.from_numpy(x)).numpy()

    def torch_adjoint(y):
        volume = torch.zeros(plain.shape, dtype=torch.float32, requires_grad=True)
        plain.project_torch(volume).backward(torch.from_numpy(y))
        return volume.grad.numpy()

    yield "torch", torch_forward, torch_adjoint, plain.shape, plain.image_shape


CONTRACT = [(case, name) for case in CASES for name, *_ in _operators(case)]


@pytest.mark.parametrize(("case", "name"), CONTRACT)
def test_operator_contract(case, name):
    """⟨Ax, y⟩ = ⟨x, Aᵀy⟩, linearity, shapes and positivity for every linear operator."""
    _, forward, adjoint, x_shape, y_shape = next(op for op in _operators(case) if op[0] == name)
    rng = np.random.default_rng(7)
    x, x2 = rng.random((2, *x_shape), dtype=np.float32)
    y = rng.random(y_shape, dtype=np.float32)
    ax, aty = forward(x), adjoint(y)
    assert ax.shape == y_shape and aty.shape == x_shape
    assert ax.dtype == np.float32 and aty.dtype == np.float32
    lhs = np.vdot(ax.astype(np.float64), y)
    rhs = np.vdot(x.astype(np.float64), aty)
    assert lhs > 0
    assert abs(lhs - rhs) <= 1e-5 * abs(lhs)
    np.testing.assert_allclose(forward(2.5 * x - 0.5 * x2), 2.5 * ax - 0.5 * forward(x2), rtol=1e-5, atol=1e-4)
    assert ax.min() >= 0 and aty.min() >= 0


def test_forward_is_the_sum_of_shifted_slices():
    """One view: Σ_k ndimage.shift(slice_k) placed in the EI equals A_n·x (float64).

    Construction: a zero canvas with a margin M around the EI; slice k is
    pasted with its voxel (0, 0) at canvas index M + floor(c), c = the EI
    position of that voxel from ``geometry.project_ei``; the canvas is shifted
    by the fractional part of c with linear interpolation; the EI is the
    canvas' central h × w window.
    """
    p = _projector("b8-offbox")
    geometry, view = p.geometry, p.views[2]
    rng = np.random.default_rng(3)
    volume = rng.random(p.shape)
    h = w = geometry.ei_size_px
    nz, ny, nx = p.shape
    margin = 2 * max(ny, nx, h, w)
    expected = np.zeros((h, w))
    x0, y0 = p.grid.axis_um("x")[0], p.grid.axis_um("y")[0]
    for k, z in enumerate(p.grid.axis_um("z")):
        cu, cv = geometry.project_ei(np.array([[x0, y0, z]]), view)
        iu, iv = int(np.floor(cu[0])), int(np.floor(cv[0]))
        canvas = np.zeros((h + 2 * margin, w + 2 * margin))
        canvas[margin + iv : margin + iv + ny, margin + iu : margin + iu + nx] = volume[k]
        shifted = scipy.ndimage.shift(canvas, (cv[0] - iv, cu[0] - iu), order=1, mode="constant")
        expected += shifted[margin : margin + h, margin : margin + w]
    np.testing.assert_allclose(p.forward_view(volume, 2), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", ["b8-5views", "b8-offbox"])
def test_system_matrix_matches_the_kernels(case):
    p = _projector(case)
    matrix = p.system_matrix(np.float64)
    rng = np.random.default_rng(11)
    x = rng.random(p.shape)
    y = rng.random(p.image_shape)
    np.testing.assert_allclose(p.forward(x).ravel(), matrix @ x.ravel(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(p.adjoint(y).ravel(), matrix.T @ y.ravel(), rtol=1e-12, atol=1e-12)
    assert matrix.data.min() > 0
    # Bilinear weights sum to 1 per voxel and view wherever the footprint stays on the EI.
    per_view = np.asarray(matrix.sum(axis=0)).ravel()
    assert per_view.max() <= p.n_views * (1 + 1e-12)


def test_unit_impulse_lands_where_the_geometry_projects_the_voxel():
    p = _projector("b8-5views")
    nz, ny, nx = p.shape
    centres = p.grid.points_um()
    for k, j, i in [(0, 20, 30), (nz // 2, ny // 2, nx // 2), (nz - 1, 35, 17)]:
        impulse = np.zeros(p.shape)
        impulse[k, j, i] = 1.0
        images = p.forward(impulse)
        assert images.min() >= 0
        for n, view in enumerate(p.views):
            image = images[n]
            assert np.count_nonzero(image) <= 4
            assert image.sum() == pytest.approx(1.0, abs=1e-12)  # footprint inside the EI
            rows, cols = np.indices(image.shape)
            u, v = p.geometry.project_ei(centres[k, j, i][None], view)
            assert (image * cols).sum() == pytest.approx(u[0], abs=1e-9)
            assert (image * rows).sum() == pytest.approx(v[0], abs=1e-9)


def test_grid_pitch_is_the_object_pixel_and_covers_the_box():
    for geometry, nz, bounds in CASES.values():
        grid = recon_grid(geometry, nz, bounds) if bounds else recon_grid(geometry, nz)
        dx, dy, dz = grid.spacing_um
        assert dx == pytest.approx(geometry.um_per_px) and dy == pytest.approx(geometry.um_per_px)
        box = bounds or ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))
        for (lo, hi), (glo, ghi) in zip(box[:2], grid.bounds_um[:2]):
            assert glo <= lo and ghi >= hi and (ghi - glo) - (hi - lo) < geometry.um_per_px
        assert grid.bounds_um[2] == tuple(box[2]) and grid.shape[0] == nz


def test_a_lateral_shift_of_the_volume_shifts_the_images():
    """Translation invariance: moving the object by one voxel moves every EI by one pixel."""
    p = _projector("b8-5views")
    rng = np.random.default_rng(5)
    volume = np.zeros(p.shape)
    volume[:, 10:40, 10:40] = rng.random((p.shape[0], 30, 30))
    moved = np.roll(volume, (2, -3), axis=(1, 2))
    np.testing.assert_allclose(p.forward(moved), np.roll(p.forward(volume), (2, -3), axis=(1, 2)), atol=1e-12)


@pytest.mark.parametrize("psf", [0.0, 1.3])
def test_sensitivities_equal_the_operator_applied_to_ones(psf):
    p = _projector("b8-5views", psf_sigma_px=psf)
    np.testing.assert_allclose(p.ones_forward, p.forward(np.ones(p.shape, np.float32)))
    total = np.zeros(p.shape)
    for n in range(p.n_views):
        back = p.adjoint_view(np.ones(p.image_shape[1:], np.float32), n)
        np.testing.assert_allclose(p.view_ones_adjoint(n), back, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(p.view_ones_forward(n), p.ones_forward[n])
        total += back
    np.testing.assert_allclose(p.ones_adjoint, total, rtol=1e-5)
    assert not p.ones_adjoint.flags.writeable


@pytest.mark.parametrize("psf", ["none", "constant", "depth"])
def test_the_fused_step_equals_back_projection_then_step(psf):
    """adjoint_view_step = max(0, x + λ·r·c·A_nᵀy) in place, with zero factors leaving voxels, PSF bands too."""
    geometry, nz, _ = CASES["b8-5views"]
    sigma = {"none": 0.0, "constant": 1.3,
             "depth": np.linspace(0.2, 2.0, len(geometry.used_views) * nz).reshape(len(geometry.used_views), nz)}[psf]
    p = ShiftAddProjector(geometry, nz, psf_sigma_px=sigma)
    rng = np.random.default_rng(3)
    for n in (0, p.n_views - 1):
        image = rng.normal(size=p.image_shape[1:]).astype(np.float32)
        volume = rng.random(p.shape, dtype=np.float32)
        rows = rng.random(p.shape[:2], dtype=np.float32) * (rng.random(p.shape[:2]) > 0.2)
        cols = rng.random((nz, p.shape[2]), dtype=np.float32)
        expected = np.maximum(0, volume + 0.7 * rows[:, :, None] * cols[:, None, :] * p.adjoint_view(image, n))
        out = p.adjoint_view_step(image, n, volume, rows, cols, 0.7)
        assert out is volume
        np.testing.assert_allclose(volume, expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(BenchError, match="C-contiguous float32"):
        p.adjoint_view_step(image, 0, volume.astype(np.float64), rows, cols, 0.7)
    with pytest.raises(BenchError, match="row_scale and col_scale must have shapes"):
        p.adjoint_view_step(image, 0, volume, rows[:-1], cols, 0.7)


def test_torch_wrapper_gradient():
    p = ShiftAddProjector(BASE.binned(8).subset([1, 10]), 3)
    volume = torch.rand(p.shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(p.project_torch, (volume,), eps=1e-6, atol=1e-8, fast_mode=True)
    weights = torch.rand(p.image_shape, dtype=torch.float64)
    (p.project_torch(volume) * weights).sum().backward()
    np.testing.assert_allclose(volume.grad.numpy(), p.adjoint(weights.numpy()), rtol=1e-12)


def test_bad_input_is_refused():
    geometry = BASE.binned(8)
    for nz in (0, -3, 2.5):
        with pytest.raises(ParameterError):
            ShiftAddProjector(geometry, nz)
    with pytest.raises(ParameterError):
        ShiftAddProjector(geometry, 5, psf_sigma_px=-1.0)
    p = ShiftAddProjector(geometry, 5)
    with pytest.raises(BenchError, match="shape"):
        p.forward(np.zeros((4, 5, 6), np.float32))
    with pytest.raises(BenchError, match="shape"):
        p.adjoint(np.zeros((3, 56, 56), np.float32))
    with pytest.raises(BenchError, match="out of range"):
        p.forward_view(np.zeros(p.shape, np.float32), p.n_views)
    with pytest.raises(BenchError, match="psf"):
        ShiftAddProjector(geometry, 5, psf_sigma_px=1.0).system_matrix()


def _reference_forward(volume, iu, wu0, wu1, iv, wv0, wv1, image_shape):
    """out[n, v, u] = Σ_k Σ_taps w · volume[k, v − iv − ty, u − iu − tx], one tap and slice at a time (numpy)."""
    out = np.zeros(image_shape)
    nz, ny, nx = volume.shape
    _, h, w = image_shape
    for n in range(image_shape[0]):
        for k in range(nz):
            for ty, wy in enumerate((wv0[n, k], wv1[n, k])):
                for tx, wx in enumerate((wu0[n, k], wu1[n, k])):
                    dv, du = iv[n, k] + ty, iu[n, k] + tx  # image position of voxel (0, 0) for this tap
                    v0, v1, u0, u1 = max(0, dv), min(h, ny + dv), max(0, du), min(w, nx + du)
                    if v1 > v0 and u1 > u0:
                        out[n, v0:v1, u0:u1] += wy * wx * volume[k, v0 - dv : v1 - dv, u0 - du : u1 - du]
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_blocked_kernels_match_a_tap_by_tap_reference(dtype):
    """Sizes that are no multiple of the row and slice blocks, shifts that leave the EI on every side,
    integer shifts (a zero tap) and a volume larger than the EIs: the kernels equal the reference and
    the adjoint is its transpose."""
    rng = np.random.default_rng(4)
    n_views, nz, ny, nx, h, w = 5, 2 * _SLICE_BLOCK + 3, _ROW_BLOCK + 7, 41, 2 * _ROW_BLOCK + 5, 29
    iu = rng.integers(-45, 35, (n_views, nz))
    iv = rng.integers(-30, 45, (n_views, nz))
    fu, fv = rng.random((2, n_views, nz))
    fu[0] = 0  # view 0: integer shifts along u
    fv[1, ::2] = 0
    iu[2], iv[2] = -nx, -ny  # view 2 sees only the last voxel of each slice, in pixel (0, 0)
    fu, fv = fu.astype(dtype), fv.astype(dtype)
    taps = (iu, 1 - fu, fu, iv, 1 - fv, fv)
    volume = rng.random((nz, ny, nx)).astype(dtype)
    images = rng.random((n_views, h, w)).astype(dtype)
    forward = np.full((n_views, h, w), np.nan, dtype)
    adjoint = np.full((nz, ny, nx), np.nan, dtype)
    _forward_kernel(volume, *taps, forward)
    _adjoint_kernel(images, *taps, adjoint)
    tolerance = 1e-5 if dtype == np.float32 else 1e-12
    expected = _reference_forward(volume.astype(np.float64), *taps, forward.shape)
    np.testing.assert_allclose(forward, expected, rtol=tolerance, atol=tolerance)
    assert np.count_nonzero(expected[2]) == 1 and expected[2, 0, 0] > 0
    # The adjoint: ⟨A x, y⟩ = ⟨x, Aᵀ y⟩, and a few voxels of Aᵀ y as ⟨A e_kji, y⟩ of the reference.
    lhs = np.vdot(expected, images.astype(np.float64))
    assert abs(lhs - np.vdot(volume.astype(np.float64), adjoint.astype(np.float64))) <= tolerance * abs(lhs)
    unit = np.zeros((nz, ny, nx))
    for k, j, i in [(0, 0, 0), (nz - 1, ny - 1, nx - 1), (_SLICE_BLOCK, _ROW_BLOCK, 20), (5, 3, nx - 1)]:
        unit[k, j, i] = 1.0
        column = _reference_forward(unit, *taps, forward.shape)
        unit[k, j, i] = 0.0
        assert adjoint[k, j, i] == pytest.approx(np.vdot(column, images.astype(np.float64)), rel=tolerance,
                                                 abs=tolerance)
